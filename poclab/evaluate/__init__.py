"""Evaluation: the completion table of the paper and what helps to read it.

- :mod:`~poclab.evaluate.evaluation`: every row of the table (P-VAE, SLT, baselines) on a split of a data set;
- :mod:`~poclab.evaluate.baselines`: the "input only" and retrieval baselines;
- :mod:`~poclab.evaluate.compare`: one shape, one mask: input, completion and ground truth, scored;
- :mod:`~poclab.evaluate.paired_comparison`: two reports shape by shape, with bootstrap intervals;
- :mod:`~poclab.evaluate.quality_bar`: the shipped models' quality bar, check by check;
- :mod:`~poclab.evaluate.latent_space`: interpolation paths in the P-VAE's latent space and their smoothness.
"""
