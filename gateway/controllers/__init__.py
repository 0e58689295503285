"""Pure controllers: displacement-based base velocity (Algorithm 1) and the per-joint MRAC."""
