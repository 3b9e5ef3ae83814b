"""Parts shared by MWM and DreamerV2: layers, distributions, RSSM, actor-critic, replay, optimisers.

Shape legend, used in comments throughout the package:

- ``B`` batch (sequences or frames), ``T`` time steps of a replayed window, ``H`` imagination horizon
- ``N`` tokens (``N = 1 + P``: CLS + patches), ``P`` patches / conv tokens (64 for 64x64 frames), ``D`` width
- ``C`` image channels, ``S`` stochastic variables, ``K`` classes per variable, ``A`` action dimensions
- ``F`` RSSM feature size (``S*K + deter``), ``E`` embedding size
"""
