"""Characters in the wild (paper section 4.4): tracked crops and mapping results back into the frames.

The masked losses (Eq. 10, 11) live with the other deformation losses in
:mod:`neuralpuppet.deform.losses` (``LossWeights(masked=True, mask=0)``).
"""
