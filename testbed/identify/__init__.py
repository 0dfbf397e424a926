"""Identification from logged runs: the kinematic and dynamic bicycles (tire fits included), and a real
car's actuators and friction calibrated to its logs."""
