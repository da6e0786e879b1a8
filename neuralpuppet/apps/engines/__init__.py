"""The puppet out to engines and rig tools: glTF 2.0, Spine 4.2 JSON and Godot 4 scenes.

:mod:`.scene` turns a trained run and poses of it into one format-neutral
:class:`~.scene.EngineScene`; each writer module turns that into its format's files.
"""
