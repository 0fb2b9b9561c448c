"""The stbn command line."""
