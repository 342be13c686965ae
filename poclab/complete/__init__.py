"""Completion: a shape in, one SLT pass, a completed shape out (paper section 3.2).

- :mod:`~poclab.complete.shape_input`: a mesh or SDF file as the model's N^3 grid, partial meshes of given tiles;
- :mod:`~poclab.complete.completer`: :class:`~poclab.complete.completer.Completer`, encode -> SLT -> decode;
- :mod:`~poclab.complete.onnx_runtime`: the SLT's forward pass on ONNX Runtime (an optional runtime);
- :mod:`~poclab.complete.refine`: AutoDecoder refinement of latent codes (paper section 4.2, appendix E.2);
- :mod:`~poclab.complete.slt_ad`: SLT-AD and its chained variants (paper appendix A.1, Table 5);
- :mod:`~poclab.complete.retrieval_index`: the P-VAE latents of a set of shapes, searched at the given tiles (the
  retrieval baseline, neighbour starts);
- :mod:`~poclab.complete.sampling`: :class:`~poclab.complete.sampling.SampledCompleter`, K sampled completions
  of one input by the flow sampler (not in the paper), with its settings in
  :mod:`~poclab.complete.sampling_settings`.
"""
