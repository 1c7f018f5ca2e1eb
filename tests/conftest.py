"""Test-wide settings: fail on any PRNG key reuse."""

import jax

jax.config.update("jax_debug_key_reuse", True)
