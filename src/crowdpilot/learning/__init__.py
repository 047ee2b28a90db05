"""Augmentation, backtracking, behaviour cloning, learn-from-intervention DAgger and the baselines."""
