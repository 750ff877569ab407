"""Plant simulator: the hydraulic model with drives and sensors, and its PLC process."""
