# @package _global_
# The paper's two-link experiment exactly as written (section IV), i.e. ptsf_torch 0.1's
# behaviour:
# - zero prior mean for the GPs of d (paper sec. III-A, m_j = 0). Lemma 1 then assumes that d
#   itself is a sample of the zero-mean GP with sigma_f = 1, which the paper's d (constant 30 + an
#   offset in [-15, 15]) is not: the uniform bound check fails in most runs (README);
# - Theorem 1's gain rule only (the QP is infeasible at window starts, solved with slack);
# - no sampled-data margin (h dips to ~-1e-6 .. -5e-5 between and at samples).
# The default `two_link` differs in exactly these three settings.
experiment_name: two_link_paper_literal
gp:
  mean:
    kind: zero
safety:
  gains:
    kind: theorem1
  sampled_data:
    constant: 0.0
    drift_factor: 0.0

# the paper's zero-mean GP fails the uniform bound check (coverage 0.11 < 0.98): reproduce it
# anyway, the failed check marked in metrics.json and the console table (ptsf_torch/learning/health.py)
health:
  on_failure: warn
