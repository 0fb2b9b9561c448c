"""The stbn command line."""

# This folder is the package stbn.client (through src/stbn/client); imported under another
# name it would load every module twice, with two copies of its state.
if __name__ != "stbn.client":
    raise ImportError(f"import this folder as stbn.client, not {__name__} (README, Package layout)")
