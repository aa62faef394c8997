"""Low-level ego driving: vehicle model, hybrid A* planner, MPC tracker, emergency brake."""
