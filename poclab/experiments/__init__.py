"""Experiments beyond the paper that the core commands do not use; the model card measures them.

- :mod:`~poclab.experiments.surface_rescue`: commit unknown tiles that decode to no surface to training tiles;
- :mod:`~poclab.experiments.rescue_diagnosis`, :mod:`~poclab.experiments.rescue_plot`: what the rescue changes.
"""
