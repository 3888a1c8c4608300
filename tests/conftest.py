"""Test configuration: float64 for the whole suite (the models must keep float32 where given).

x64 is switched on here, never by the library at import. Tests that check float32 behaviour pass
float32 arrays explicitly.
"""

import jax

jax.config.update("jax_enable_x64", True)
