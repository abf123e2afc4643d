"""The benchmark stage: sceneloc and the SIFT baseline on the same frames, metrics, plots, report."""
