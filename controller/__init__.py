"""Control numerics (estimation, identification, MPC, PID, modes) and the controller service."""
