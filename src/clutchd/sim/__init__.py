"""Virtual vehicle: a P2 hybrid driveline plant and the ECUs clutchd talks to (restbus)."""
