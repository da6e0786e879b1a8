"""neuralpuppet: generative layered cartoon characters (Poursaeed et al., "Neural Puppet").

Layers, bottom to top (a module imports only from its own layer or those below it;
``tests/test_layers.py`` checks this and that no two modules import each other):

- ``errors``    the exception types every message of the tool is raised as
- ``utils``     atomic writes, image and checkpoint reading with one-line errors, the run folder,
                pixel conversions and picture colours (``utils.images``), the stage log, signals
- ``geometry``  polygons, triangulation, mesh quality, point location (no torch models, no I/O)
- ``puppet``    the layered deformable puppet (paper section 3.1): build, save, load, show
- ``render``    the differentiable layered-mesh renderer R(V, F, I_uv)
- ``data``      frames from folders / videos / sprite sheets, the split, ground truth, procedural characters
- ``refine``    the appearance refinement network, pix2pix G and WGAN-GP critic (section 3.3)
- ``deform``    the deformation network (section 3.2): the model (``deform.stage``), its losses
  (Eq. 1-4, ARAP in ``deform.arap``), its training, test-time fits and the limb search
- ``wild``      characters in the wild (section 4.4): tracking, crops, masked losses' data
- ``pipeline``  a trained run: deformation then refinement, and the refinement stage's data
- ``apps``      in-betweening, constrained deformation, correspondence, high resolution, export (section 4)
- ``eval``      the paper's evaluation: Table 1 and 2, the flow and DAE baselines, reports
- ``serve``     the local web pages: the start screen (frames in, painted template, training
                jobs, keypoints) and the posing page over a run (through ``pipeline`` and ``apps``)
- ``cli``       the command line; nothing imports it
"""

__version__ = "0.1.0"
