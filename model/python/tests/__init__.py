"""Python tests of the exporter, the .bin writer and the PyTorch reference (unittest)."""
