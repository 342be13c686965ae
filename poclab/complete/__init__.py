"""Completion: a shape in, one SLT pass, a completed shape out (paper section 3.2).

- :mod:`~poclab.complete.shape_input`: a mesh or SDF file as the model's N^3 grid, partial meshes of given tiles;
- :mod:`~poclab.complete.completer`: :class:`~poclab.complete.completer.Completer`, encode -> SLT -> decode;
- :mod:`~poclab.complete.onnx_runtime`: the SLT's forward pass on ONNX Runtime (an optional runtime);
- :mod:`~poclab.complete.refine`: AutoDecoder refinement of latent codes (paper section 4.2, appendix E.2);
- :mod:`~poclab.complete.slt_ad`: SLT-AD and its chained variants (paper appendix A.1, Table 5).
"""
