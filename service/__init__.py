"""The mask service: REST API, job queue and shared cache."""

# This folder is the package stbn.service (through src/stbn/service); imported under another
# name it would load every module twice, with two copies of its state.
if __name__ != "stbn.service":
    raise ImportError(f"import this folder as stbn.service, not {__name__} (README, Package layout)")
