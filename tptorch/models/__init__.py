"""Trajectory and condition models: TP-GMM, TP-HSMM (and its temporal part, hsmm), preconditions and effects."""
