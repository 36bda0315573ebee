"""Algorithms as pure functions over stacked member parameters: the ensemble (paper Eq. 1-3),
UPQ / Off2OnRL (Eq. 4-6), SAC (the N = 1, beta = 0 case) and CQL (offline pretraining)."""
