"""Property-based fuzzing of every reader of user files: random mutations of a valid file either read or
raise the reader's one-line user error (InputError / ConfigError); never another exception (a traceback), and
never a warning (numpy overflow and the like are turned into errors by the test settings)."""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cbm.errors import InputError

EXAMPLES = int(__import__("os").environ.get("CBM_FUZZ_EXAMPLES", "120"))

# --- valid seeds ---------------------------------------------------------------------------------------


def _lp_seed() -> bytes:
    return b"# lights\n3\nimg_0.jpg 0.1 0.2 0.97\nimg_1.jpg -0,5 0,1 0,8\nimg 2.jpg 0 0 1\nextra.jpg 1 0 0\n"


def _ptm_seed(fmt: str) -> bytes:
    from cbm.io.ptm import encode_lrgb, encode_rgb, rgb_to_lrgb, write_ptm

    rng = np.random.default_rng(0)
    c = rng.uniform(-50, 150, (3, 4, 3, 6))
    d = encode_rgb(c) if fmt == "rgb" else encode_lrgb(*rgb_to_lrgb(c))
    with tempfile.TemporaryDirectory() as t:
        p = Path(t) / "s.ptm"
        write_ptm(p, d)
        return p.read_bytes()


def _rti_seed() -> bytes:
    from cbm.io.rti import encode_hsh, write_rti

    rng = np.random.default_rng(1)
    with tempfile.TemporaryDirectory() as t:
        p = Path(t) / "s.rti"
        write_rti(p, encode_hsh(rng.normal(size=(3, 2, 3, 9))))
        return p.read_bytes()


POSITIONS_SEED = b"""# positions
settle_s: 0.5
positions:
- {name: p00, azimuth: 0.0, elevation: 15.7}
- {name: p01, azimuth: 137.5, elevation: 27.1}
- {name: p02, azimuth: 275.0, elevation: 38.6}
- {name: p03, azimuth: 52.5, elevation: 50.0}
- {name: p04, azimuth: 190.0, elevation: 61.5}
- {name: p05, azimuth: 327.5, elevation: 73.0}
- {name: p06, azimuth: 105.0, elevation: 80.0, settle_s: 1.0}
"""

RIG_SEED = b"""name: bench
arm:
  driver: grbl
  port: /dev/ttyUSB0
  azimuth: {axis: X, units_per_degree: 1.0, offset: 0.0, min_deg: -360, max_deg: 360}
  settle_s: 0.5
camera:
  driver: v4l2
  device: /dev/video0
  width: 1920
  height: 1080
projector:
  driver: framebuffer
  device: /dev/fb0
"""

# --- mutations -----------------------------------------------------------------------------------------
INTERESTING = [b"0", b"-1", b"1e999", b"nan", b"-0", b"99999999999999999999", b"\x00", b"\xff\xfe", b"\n",
               b" ", b",", b"#", b"{", b"]", b"- ", b": ", b"PTM_1.2\n", b"#HSH1.2\n", b"3\n", b"\r\n", b"'",
               b"\"", b"&a", b"*a", b"!!python/object:os.system", b"~", b"1.5", b"1e200", b"1e-200", b"3.5e38",
               b"1e-45", b"65536", b"4294967296"]

mutation = st.one_of(
    st.tuples(st.just("flip"), st.integers(0, 1 << 20), st.integers(0, 255)),
    st.tuples(st.just("insert"), st.integers(0, 1 << 20), st.sampled_from(INTERESTING)),
    st.tuples(st.just("insert"), st.integers(0, 1 << 20), st.binary(min_size=1, max_size=8)),
    st.tuples(st.just("delete"), st.integers(0, 1 << 20), st.integers(1, 16)),
    st.tuples(st.just("truncate"), st.integers(0, 1 << 20), st.just(0)),
    st.tuples(st.just("dup"), st.integers(0, 1 << 20), st.integers(1, 64)),
    st.tuples(st.just("number"), st.integers(0, 1 << 20), st.sampled_from(INTERESTING[:7] + INTERESTING[-7:])),
)


def mutate(blob: bytes, ops: list[tuple[str, int, Any]]) -> bytes:
    b = bytearray(blob)
    for op, pos, arg in ops:
        i = pos % (len(b) + 1)
        if op == "flip" and b:
            b[i % len(b)] = int(arg)
        elif op == "insert":
            b[i:i] = bytes(arg)
        elif op == "delete":
            del b[i:i + int(arg)]
        elif op == "truncate":
            del b[i:]
        elif op == "dup":
            b[i:i] = b[i:i + int(arg)]
        elif op == "number":
            # replace the digit run at or after i with an interesting number
            j = i
            while j < len(b) and not chr(b[j]).isdigit():
                j += 1
            k = j
            while k < len(b) and (chr(b[k]).isdigit() or b[k] in b".,"):
                k += 1
            if j < len(b):
                b[j:k] = bytes(arg)
    return bytes(b)


def _check(reader: Callable[[Path], object], suffix: str, blob: bytes, errors: tuple[type[BaseException], ...]
           ) -> None:
    with tempfile.TemporaryDirectory() as t:
        p = Path(t) / f"f{suffix}"
        p.write_bytes(blob)
        try:
            reader(p)
        except errors as exc:
            # the CLI prints the first line; it must say which file is wrong
            first = str(exc).splitlines()[0] if str(exc) else ""
            assert p.name in first, f"first line of the error must name the file: {str(exc)!r}"


FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow])


Reader = tuple[str, Callable[[Path], object], str, bytes, tuple[type[BaseException], ...]]


def _readers() -> list[Reader]:
    from cbm.io.lp import read_lp
    from cbm.io.ptm import read_ptm
    from cbm.io.rti import read_rti

    out: list[Reader] = [
        ("lp", read_lp, ".lp", _lp_seed(), (InputError,)),
        ("ptm-rgb", read_ptm, ".ptm", _ptm_seed("rgb"), (InputError,)),
        ("ptm-lrgb", read_ptm, ".ptm", _ptm_seed("lrgb"), (InputError,)),
        ("rti", read_rti, ".rti", _rti_seed(), (InputError,)),
    ]
    from cbm.io.loaders import load_any

    out.append(("load_any-ptm", lambda p: load_any(p).render(np.array([[0.3, 0.2, 0.93]])), ".ptm",
                _ptm_seed("rgb"), (InputError,)))
    try:
        from rig.errors import ConfigError
        from rig.positions import load_positions

        out.append(("positions", load_positions, ".yaml", POSITIONS_SEED, (ConfigError,)))
    except ImportError:  # pragma: no cover - the lead's module not there yet
        pass
    try:
        from rig.config import load_rig_config
        from rig.errors import ConfigError as CE

        out.append(("rig", load_rig_config, ".yaml", RIG_SEED, (CE,)))
    except ImportError:  # pragma: no cover
        pass
    return out


READERS = _readers()


@pytest.mark.parametrize(("name", "reader", "suffix", "seed", "errors"), READERS, ids=[r[0] for r in READERS])
def test_seed_is_valid(name: str, reader: Callable[[Path], object], suffix: str, seed: bytes,
                       errors: tuple[type[BaseException], ...]) -> None:
    with tempfile.TemporaryDirectory() as t:
        p = Path(t) / f"f{suffix}"
        p.write_bytes(seed)
        reader(p)  # the unmutated seed must read, or the fuzzing only exercises the first error


@pytest.mark.parametrize(("name", "reader", "suffix", "seed", "errors"), READERS, ids=[r[0] for r in READERS])
@FUZZ
@given(ops=st.lists(mutation, min_size=1, max_size=4))
def test_mutations_never_crash(name: str, reader: Callable[[Path], object], suffix: str, seed: bytes,
                               errors: tuple[type[BaseException], ...], ops: list[tuple[str, int, Any]]) -> None:
    _check(reader, suffix, mutate(seed, ops), errors)


@pytest.mark.parametrize(("name", "reader", "suffix", "seed", "errors"), READERS, ids=[r[0] for r in READERS])
@FUZZ
@given(blob=st.binary(max_size=256))
def test_random_bytes_never_crash(name: str, reader: Callable[[Path], object], suffix: str, seed: bytes,
                                  errors: tuple[type[BaseException], ...], blob: bytes) -> None:
    _check(reader, suffix, blob, errors)


YAML_READERS = [r for r in READERS if r[2] == ".yaml"]


@pytest.mark.parametrize(("name", "reader", "suffix", "seed", "errors"), YAML_READERS,
                         ids=[r[0] for r in YAML_READERS])
def test_yaml_tags_are_config_errors(name: str, reader: Callable[[Path], object], suffix: str, seed: bytes,
                                     errors: tuple[type[BaseException], ...]) -> None:
    """Unknown tags (and a file holding just '=') once escaped rig/yamlconf.py as yaml ConstructorError
    tracebacks; found by the fuzzer above, fixed there."""
    for blob in (seed.replace(b"settle_s: 0.5", b"settle_s: !foo 0.5"), b"=",
                 seed.replace(b"settle_s: 0.5", b"settle_s: !!python/object:os.system 0.5")):
        with tempfile.TemporaryDirectory() as t:
            p = Path(t) / f"f{suffix}"
            p.write_bytes(blob)
            with pytest.raises(errors) as e:
                reader(p)
            assert p.name in str(e.value).splitlines()[0]
