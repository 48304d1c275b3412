"""aortaiga._config.device_array / host_or_traced: host data on the device without compiling."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax._src import monitoring  # (un)registering listeners

from aortaiga._config import device_array, host_or_traced


def _compiles(fn):
    events = []

    def listen(event, duration, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            events.append(duration)

    monitoring.register_event_duration_secs_listener(listen)
    try:
        out = fn()
    finally:
        monitoring.unregister_event_duration_listener(listen)
    return out, len(events)


def test_host_data_needs_no_compilation():
    x = np.random.default_rng(0).normal(size=(13, 7, 3))  # a shape no other test uses
    y, n = _compiles(lambda: device_array(x, dtype=np.float64))
    assert n == 0 and isinstance(y, jax.Array) and y.dtype == jnp.float64
    np.testing.assert_array_equal(np.asarray(y), x)
    z, n = _compiles(lambda: host_or_traced(y, lambda a: a.reshape(7, 13, 3)[2:5]))
    assert n == 0
    np.testing.assert_array_equal(np.asarray(z), x.reshape(7, 13, 3)[2:5])
    _, n = _compiles(lambda: jnp.asarray(np.ones((13, 7, 5))))  # what device_array avoids
    assert n >= 1


def test_scalars_lists_and_tracers():
    assert host_or_traced(device_array(np.ones(1)), lambda a: a.reshape(())).shape == ()
    assert device_array(3, dtype=np.int32).dtype == jnp.int32
    f = jax.jit(lambda a: device_array([a, 2.0 * a]).sum())  # a list of tracers
    assert float(f(jnp.asarray(1.5))) == 4.5
    g = jax.grad(lambda a: host_or_traced(a, lambda b: b.reshape(2, 2)).sum() * 3.0)
    np.testing.assert_array_equal(np.asarray(g(jnp.ones(4))), 3.0)
