"""neuralpuppet: generative layered cartoon characters (Poursaeed et al., "Neural Puppet").

Layers, bottom to top (imports point one way, downwards):

- ``geometry``  polygons, triangulation, mesh quality, ARAP (no torch models, no I/O)
- ``puppet``    the layered deformable puppet (paper section 3.1): build, save, load, show
- ``data``      frames from folders / videos / sprite sheets, procedural characters
- ``render``    the differentiable layered-mesh renderer R(V, F, I_uv)
- ``deform``    the deformation network and its training (section 3.2)
- ``cli``       the command line; nothing imports it
"""

__version__ = "0.1.0"
