"""OpenCL engines: kernel sources (*.cl), their host drivers and NumPy references."""
