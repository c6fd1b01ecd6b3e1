"""Layer 4, control: references, nominal laws, models of d (zero | gp | oracle) and the
controllers that combine them with the safety filter (imports core ... safety)."""
