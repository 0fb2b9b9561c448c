"""OpenCL engines: kernel sources (*.cl), their host drivers and NumPy references."""

# This folder is the package stbn.kernels (through src/stbn/kernels); imported under another
# name it would load every module twice, with two copies of its state.
if __name__ != "stbn.kernels":
    raise ImportError(f"import this folder as stbn.kernels, not {__name__} (README, Package layout)")
