"""The deformation network and its training (paper section 3.2)."""
