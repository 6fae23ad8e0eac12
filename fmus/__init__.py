"""FMI 2.0 co-simulation FMUs of the plant and the controller (pythonfmu), their build, and
the co-simulation master (fmpy)."""
