"""Infrastructure shared by the project's packages (environment, controllers, baselines, benchmarks).

- :mod:`wmr_infra.native`: C sources built into a cached shared library, C functions loaded from it
  through ctypes, and the thread defaults of the compiled batch loops.
- :mod:`wmr_infra.casadi_lock`: the process-wide lock around CasADi's symbolic layer.
- :mod:`wmr_infra.files`: atomic file writes.

The modules are imported by name; this package imports none of them, so importing one costs only its
own dependencies.
"""
