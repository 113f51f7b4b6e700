"""Benchmarks that measure the pipeline's own code against reference tools, run as `python -m bench.<name>`."""

# before any benchmark imports mujoco: abc_core.sim picks the offscreen GL backend, which MuJoCo reads on import
import abc_core.sim  # noqa: F401
