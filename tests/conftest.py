"""Test configuration: float64 for the whole suite (the models must keep float32 where given).

x64 is switched on here, never by the library at import. Tests that check float32 behaviour pass
float32 arrays explicitly.
"""

import jax

jax.config.update("jax_enable_x64", True)
# Start JAX's backends now: the commands run in-process by the CLI tests split the CPU into
# host devices only where JAX has not started (sharding.split_cpu), and the suite's device count
# must not depend on which test runs first. Splitting is tested in subprocesses.
jax.devices()
