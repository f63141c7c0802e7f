"""What judges a design: disturbances, closed-loop simulation, metrics, constraints,
comparison against the baseline, and report rendering. Imports ``design``, never the
reverse."""
