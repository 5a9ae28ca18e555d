"""The bottom layer: vocabulary and mechanisms every other part of mapvla uses.

Nothing here imports from the rest of :mod:`mapvla` (the rule that keeps the layers acyclic; a test
checks it). ``io`` holds the one atomic writer and the numpy-aware JSON encoding; ``train_state`` the
one save/load of an optimisation run's state (model or prompt tensors, optimiser moments, RNG).
"""
