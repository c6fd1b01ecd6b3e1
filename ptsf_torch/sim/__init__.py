"""Layer 5, sim: the closed-loop rollout and the PTSf metrics (Definitions 1-2: tolerant,
strict, certified)."""
