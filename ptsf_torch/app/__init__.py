"""Layer 7, app: the config schema and validation, composition from a config (``compose``), the
GP cache, job bookkeeping and the entry points train / bench / report / finetune / feasibility.
The only layer that knows Hydra and config keys."""
