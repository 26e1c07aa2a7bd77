"""What wraps the learned policy at deployment: the safety shield (no step leaves the valid
set), the local refinement (constrained Jacobian steps near the goals) and the global fallback
(goal configurations from a pool of postures, reached by checked segments)."""
