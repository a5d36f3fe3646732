"""Online trajectory refinement (eq. 11) and preemptive tuning (Algorithm 1, eqs. 20-23)."""
