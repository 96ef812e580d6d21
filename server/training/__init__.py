"""Training and what measures it: the background worker, the learning loop of Algorithm 1, seeded
evaluation in the simulator, the experiment's training-config check and the learning curves."""
