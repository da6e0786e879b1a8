"""Applications of a trained run (paper section 4): in-betweening, user-constrained deformation, correspondence, high-resolution output, and the files they write."""
