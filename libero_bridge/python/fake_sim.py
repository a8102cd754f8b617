"""A pure-Python fake simulator, used ONLY by the generic worker's test (robofft/tests/libero.rs): it checks the
framing (JSON values both ways, floats exactly, byte arrays as the blob), Python errors, and the restart of a
crashed or hung worker without the cost of a real simulator. LIBERO's own tests run real LIBERO.
"""

import os
import time

_x = {}


def versions():
    return {"fake_sim": "1", "pid": os.getpid()}


def reset(slot, seed):
    _x[slot] = seed
    return _observe(slot)


def step(slot, action):
    _x[slot] += sum(action)
    return _observe(slot)


def _observe(slot):
    x = _x[slot]
    # Two "images": bytes of 2x3, and a bytes object the size of a 1-D array.
    return {"x": x, "slot": slot, "flags": [True, None, "s"], "_blob": [bytes([slot] * 6), bytes([int(x) % 256, 7])]}


def fail(message):
    raise ValueError(message)


def opaque():
    return object()


def crash():
    os._exit(3)


def hang(seconds):
    time.sleep(seconds)


def pid():
    return os.getpid()
