"""Standard normal draws for the drivers' acceleration noise, cheap enough for every step.

``jax.random.normal`` costs about 60% of a ring step on CPU, for two reasons (measured in
``benchmarks/ring_step_profile.py``): JAX lowers its Threefry-2x32 hash on CPU as a rolled loop
of 5 iterations, so the hash cannot fuse with the arithmetic around it, and it spends one hash
(two 32-bit words, XOR-ed into one) and one ``erf_inv`` per normal.

``normal`` uses the same Threefry-2x32 function (20 rounds, the key schedule of Salmon et al.
2011, written out round by round so XLA fuses it with its consumers), keeps both output words of
each hash, and turns each pair of words into two independent normals by Box-Muller:

    r = sqrt(-2 log u1),  z1 = +-r cos(a),  z2 = +-r sin(a),  a = (pi/2) u2,

with u1 in (0, 1] and u2 in [0, 1) from the top 23 bits of the two words and the two signs from
the low two bits of the second word (a uniform angle in one quadrant with independent random
signs is a uniform angle on the circle). sin and cos on [0, pi/2] are Taylor polynomials of
degree 11 and 12 (truncation below 6e-9, under float32 rounding). So the draws are N(0, 1) up to
float32 rounding, except that |z| <= sqrt(46 log 2) = 5.65 (u1 >= 2^-23): tails beyond
5.65 sigma, probability 1.6e-8, are cut. The stream differs from ``jax.random.normal``'s for the
same key; ``GENERATORS["threefry"]`` is that one (the simulator's default).

The fused hash makes the step faster but XLA's compile slower (it fuses the 20 rounds into
several consumers), so ``Simulator.noise_generator="box_muller"`` is opted into by long
simulation runs, not made the default.
"""

from __future__ import annotations

import math
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

Generator = Literal["box_muller", "threefry"]
ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))  # Threefry-2x32 rotation constants
KEY_PARITY = 0x1BD11BDA  # Threefry's key-schedule constant
MANTISSA_BITS = 23


def threefry2x32(k1, k2, x1, x2):
    """Threefry-2x32 with 20 rounds: uint32 key words ``k1, k2`` (scalars), counters ``x1, x2``
    (uint32 arrays of one shape) -> two uint32 arrays. Bit-identical to JAX's
    ``jax.extend.random.threefry_2x32`` hash, unrolled so that XLA fuses it."""
    ks = (k1, k2, k1 ^ k2 ^ jnp.uint32(KEY_PARITY))
    x1, x2 = x1 + ks[0], x2 + ks[1]
    for i in range(5):
        for r in ROTATIONS[i % 2]:
            x1 = x1 + x2
            x2 = ((x2 << jnp.uint32(r)) | (x2 >> jnp.uint32(32 - r))) ^ x1
        x1 = x1 + ks[(i + 1) % 3]
        x2 = x2 + ks[(i + 2) % 3] + jnp.uint32(i + 1)
    return x1, x2


def key_words(key):
    """The two uint32 words of a threefry key: a raw (2,) uint32 key or a typed key."""
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    return key[0], key[1]


def unit_interval(bits):
    """uint32 words -> floats in [0, 1) from their top 23 bits (exact multiples of 2^-23)."""
    one = jnp.uint32(0x3F800000)  # the bit pattern of 1.0f
    as_float = jax.lax.bitcast_convert_type((bits >> (32 - MANTISSA_BITS)) | one, jnp.float32)
    return as_float - 1.0


def _with_sign_of_bit(x, bits, bit: int):
    """``x`` with its sign flipped where bit ``bit`` of ``bits`` is set."""
    sign = (bits << jnp.uint32(31 - bit)) & jnp.uint32(0x80000000)
    flipped = jax.lax.bitcast_convert_type(x, jnp.uint32) ^ sign
    return jax.lax.bitcast_convert_type(flipped, jnp.float32)


SIN_COEFFS = tuple((-1) ** k / math.factorial(2 * k + 1) for k in range(6))  # a, a^3, .. a^11
COS_COEFFS = tuple((-1) ** k / math.factorial(2 * k) for k in range(7))  # 1, a^2, ..., a^12


def _even_poly(coeffs, a2):
    """sum_k coeffs[k] a2^k by Horner's rule."""
    out = jnp.full_like(a2, coeffs[-1])
    for c in coeffs[-2::-1]:
        out = out * a2 + c
    return out


def quarter_sin_cos(a):
    """(sin a, cos a) for a in [0, pi/2], Taylor polynomials of degree 11 and 12 (truncation
    below 6e-9)."""
    a2 = a * a
    return a * _even_poly(SIN_COEFFS, a2), _even_poly(COS_COEFFS, a2)


def normal(key, shape: tuple[int, ...]) -> jnp.ndarray:
    """float32 N(0, 1) draws of ``shape`` (see the module docstring); one Threefry-2x32 hash of
    counter i in [0, ceil(n/2)) gives draws i (cosine) and ceil(n/2) + i (sine) of the
    flattened array."""
    n = int(np.prod(shape))
    half = (n + 1) // 2
    k1, k2 = key_words(key)
    counter = jnp.arange(half, dtype=jnp.uint32)
    w1, w2 = threefry2x32(k1, k2, jnp.zeros_like(counter), counter)
    radius = jnp.sqrt(-2.0 * jnp.log(1.0 - unit_interval(w1)))
    sin, cos = quarter_sin_cos(unit_interval(w2) * np.float32(np.pi / 2))
    z = jnp.concatenate([_with_sign_of_bit(radius * cos, w2, 0),
                         _with_sign_of_bit(radius * sin, w2, 1)])
    return z[:n].reshape(shape)


GENERATORS = {"box_muller": normal, "threefry": jax.random.normal}
"""Name -> fn(key, shape) -> float32 N(0, 1) draws."""
