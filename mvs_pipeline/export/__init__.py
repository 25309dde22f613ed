"""Exports of a workspace for other tools: the depth maps in the COLMAP dense and MVSNet layouts
(:mod:`.layouts`, with :func:`~.layouts.export` picking by format) and the cloud and meshes
(:mod:`.models`)."""
