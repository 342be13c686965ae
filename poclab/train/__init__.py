"""Training: the P-VAE on tiles, then the SLT on the frozen P-VAE's latents (paper sections 3.1 and 3.2, appendix E).

- :mod:`~poclab.train.engine`: the loop shared by both trainers (schedule, DDP, logging, checkpoints, stops);
- :mod:`~poclab.train.run_dir`: a run's directory and the checks that make ``--resume`` safe;
- :mod:`~poclab.train.stop_request`: Ctrl-C, SIGTERM and time limits as clean stops;
- :mod:`~poclab.train.train_vae`, :mod:`~poclab.train.train_slt`: the two trainers;
- :mod:`~poclab.train.tile_bank`, :mod:`~poclab.train.latent_cache`, :mod:`~poclab.train.truth_tile_cache`,
  :mod:`~poclab.train.cache_keys`: the caches the trainers read (training tiles, P-VAE latents, ground-truth tiles).
"""
