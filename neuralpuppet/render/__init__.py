"""Differentiable renderer for layered 2D puppets (the paper's R(V, F, I_uv)).

Four stages in the manner of nvdiffrast, each a free function with documented layouts::

    frags = rasterize(vertices, faces, face_layer, H, W)     # face_id (B,H,W), bary (B,H,W,3)
    uv    = interpolate(uvs, frags, faces)                   # (B,H,W,2)
    tex   = texture(atlas, uv)                               # (B,4,H,W) premultiplied
    img   = composite(tex, frags, background)                # (B,5,H,W) rgb, a, coverage
    img   = antialias(img, frags, vertices, faces, face_layer)   # silhouette gradients

:func:`render` chains them and :class:`PuppetRenderer` holds a puppet's buffers.
"""

from neuralpuppet.render.antialias import antialias
from neuralpuppet.render.composite import composite
from neuralpuppet.render.interpolate import interpolate
from neuralpuppet.render.rasterize import Fragments, rasterize
from neuralpuppet.render.renderer import PuppetRenderer, RenderOutput, premultiply_atlas, render
from neuralpuppet.render.texture import texture

__all__ = ["Fragments", "PuppetRenderer", "RenderOutput", "antialias", "composite", "interpolate", "premultiply_atlas",
           "rasterize", "render", "texture"]
