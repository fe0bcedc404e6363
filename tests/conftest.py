import matplotlib

# Figures in tests are written to files, never shown.
matplotlib.use("Agg")
