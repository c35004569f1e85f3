"""The trajectory dataset schema: names, versions, fields and the rules that make a dataset valid.

Nothing here touches storage; `store.py` reads and writes what this module describes. The format
itself is documented in docs/dataset-format.md.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from typing import Any

from warp_dmpc.core.errors import DmpcError

SCHEMA_NAME = "warp-dmpc/trajectories"
SCHEMA_VERSION = 1
#: Versions this reader understands. A newer version is refused on open; an unknown older one
#: opens (so that `validate` can say what is wrong) but fails validation.
KNOWN_SCHEMA_VERSIONS = frozenset({1})

# Episode states in meta/status. Written by the episode's writer after its data (see store.py).
PENDING, DONE, FAILED = 0, 1, 2
STATUS_NAMES = {PENDING: "pending", DONE: "done", FAILED: "failed"}

# Chunking rule: every episode must cover whole chunks along time (see choose_chunk_len).
MAX_CHUNK_LEN = 8192
MIN_CHUNK_LEN = 100


class DatasetError(DmpcError):
    """A dataset that is missing, malformed, of an unknown schema, or that cannot be written."""


class DatasetExistsError(DatasetError):
    """An output path that already holds something, refused without overwrite or resume."""


@dataclass(frozen=True)
class FieldSpec:
    """One per-step field. `shape` uses symbols: "n" = joints, "L" = links, or integers."""

    shape: tuple[str | int, ...]
    unit: str
    description: str


#: Fields the generator writes, with per-step shapes (n = joints, L = links) and units.
FIELDS: dict[str, FieldSpec] = {
    "t": FieldSpec((), "s", "time since the start of the episode"),
    "q": FieldSpec(("n",), "rad", "true joint positions"),
    "qd": FieldSpec(("n",), "rad/s", "true joint velocities"),
    "q_meas": FieldSpec(("n",), "rad", "measured joint positions (with measurement noise)"),
    "qd_meas": FieldSpec(("n",), "rad/s", "measured joint velocities (with measurement noise)"),
    "tau": FieldSpec(("n",), "N m", "commanded joint torques"),
    "tau_applied": FieldSpec(
        ("n",), "N m", "joint torques applied to the plant, after actuator gain error and saturation"
    ),
    "qdd": FieldSpec(("n",), "rad/s^2", "true joint accelerations"),
    "tau_ext": FieldSpec(("n",), "N m", "J^T F of the external wrenches"),
    "tau_mismatch": FieldSpec(
        ("n",), "N m", "ID_nominal(q, qd, qdd) - tau: the generalised torque the nominal model misses, "
        "relative to the commanded torque (actuator error, payload, model errors, friction, wrenches)"
    ),
    "wrench": FieldSpec(
        ("L", 6), "N, N m", "external wrench per link, MuJoCo xfrc_applied layout (force, torque)"
    ),
    "q_ref": FieldSpec(("n",), "rad", "joint position reference"),
    "qd_ref": FieldSpec(("n",), "rad/s", "joint velocity reference"),
    "qdd_ref": FieldSpec(("n",), "rad/s^2", "joint acceleration reference"),
    "flange_ref": FieldSpec((3,), "m", "flange position reference in the world frame"),
    "flange_pos": FieldSpec((3,), "m", "true flange position in the world frame"),
    "payload_mass": FieldSpec((), "kg", "payload mass on the flange"),
    "saturated": FieldSpec((), "1", "1 where a commanded torque was at its limit"),
    "fault": FieldSpec((), "1", "1 where the controller caught a fault (non-finite input, output or gradient)"),
}

#: Fields every dataset must have: the ones training transitions are made of.
REQUIRED_FIELDS = ("t", "q", "qd", "tau", "tau_mismatch")

#: How training transitions are made from the fields, for step k of an episode (k + 1 in the same
#: episode): x = concat(q, qd)[k], u = tau[k] (the commanded torque: what a controller knows),
#: x_next = concat(q, qd)[k + 1],
#: disturbance = tau_mismatch[k].
transition_fields: dict[str, tuple[str, ...]] = {
    "x": ("q", "qd"),
    "u": ("tau",),
    "x_next": ("q", "qd"),
    "disturbance": ("tau_mismatch",),
}

#: Root attributes the caller of DatasetWriter.create must give; the writer adds the others.
REQUIRED_USER_ATTRS = ("robot", "mjcf", "dt_sim", "dt_ctrl", "config")
#: Root attributes every valid dataset has.
REQUIRED_ATTRS = (
    "schema", "schema_version", "robot", "mjcf", "mjcf_sha256", "dt_sim", "dt_ctrl", "config",
    "fields", "package_versions", "created", "chunk_len", "config_sha256",
)  # fmt: skip

#: Packages whose versions are recorded in `package_versions` (distribution names).
RECORDED_PACKAGES = ("warp-dmpc", "warp-lang", "mujoco", "torch", "zarr", "numpy")


def choose_chunk_len(episode_lengths: list[int]) -> int:
    """Chunk length along time such that every episode covers whole chunks.

    The largest divisor of gcd(lengths) that is at most MAX_CHUNK_LEN (8192). Whole chunks per
    episode are what let separate processes write different episodes at once and let an episode be
    rewritten without touching another's chunk files.

    Raises DatasetError if the lengths are not positive integers or the chunk would be shorter
    than MIN_CHUNK_LEN (100) steps: tiny chunks make a slow, bloated store.
    """
    lengths = [int(n) for n in episode_lengths]
    if not lengths:
        raise DatasetError("a dataset needs at least one episode")
    if any(n <= 0 or n != m for n, m in zip(lengths, episode_lengths)):
        raise DatasetError(f"episode lengths must be positive integers, got {episode_lengths!r}")
    g = 0
    for n in lengths:
        g = math.gcd(g, n)
    # The largest divisor of g not above the cap: walk divisor pairs up to sqrt(g).
    best = 1
    d = 1
    while d * d <= g:
        if g % d == 0:
            for c in (d, g // d):
                if c <= MAX_CHUNK_LEN and c > best:
                    best = c
        d += 1
    if best < MIN_CHUNK_LEN:
        shown = sorted(set(lengths))[:5]
        raise DatasetError(
            f"episode lengths {shown}{' ...' if len(set(lengths)) > 5 else ''} share no chunk of "
            f"at least {MIN_CHUNK_LEN} steps (largest common chunk {best}); make durations "
            "multiples of 0.1 s"
        )
    return best


def canonical_json(value: Any) -> str:
    """The canonical JSON text of a JSON-able value: sorted keys, no spaces, no NaN."""
    try:
        return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False,
                          allow_nan=False)  # fmt: skip
    except (TypeError, ValueError) as e:
        raise DatasetError(f"config is not JSON-able: {e}") from None


def config_sha256(config: Any) -> str:
    """SHA-256 (hex) of the canonical JSON of a resolved config. Used to refuse a resume with a
    different config."""
    return hashlib.sha256(canonical_json(config).encode("utf-8")).hexdigest()


def mjcf_sha256(mjcf_text: str) -> str:
    """SHA-256 (hex) of the MJCF text, UTF-8 encoded."""
    return hashlib.sha256(mjcf_text.encode("utf-8")).hexdigest()


def resolve_shapes(n: int, links: int | None = None, names=None) -> dict[str, tuple[int, ...]]:
    """Per-step shapes of the FIELDS `names` (default all) for an arm of n joints and `links`
    links (default n): the symbols "n" and "L" made numbers."""
    sizes = {"n": n, "L": n if links is None else links}
    return {name: tuple(sizes.get(d, d) for d in FIELDS[name].shape) for name in (names or FIELDS)}


def field_attrs(fields: dict[str, tuple[int, ...]],
                overrides: dict[str, Any] | None = None) -> dict[str, dict[str, Any]]:  # fmt: skip
    """The `fields` root attribute: {name: {"shape": [...], "unit": ..., "description": ...}}.

    Units and descriptions come from FIELDS for known names, from `overrides` (a `fields` dict
    the caller put in attrs) where given, and are empty for unknown fields.
    """
    overrides = overrides or {}
    out = {}
    for name, shape in fields.items():
        spec = FIELDS.get(name)
        extra = overrides.get(name, {}) if isinstance(overrides.get(name), dict) else {}
        out[name] = {
            "shape": [int(s) for s in shape],
            "unit": str(extra.get("unit", spec.unit if spec else "")),
            "description": str(extra.get("description", spec.description if spec else "")),
        }
    return out


def check_field_shapes(fields: dict[str, tuple[int, ...]]) -> list[str]:
    """Problems with a set of per-step field shapes: required fields missing, or shapes that
    disagree with the schema (all "n" fields must share one n, all "L" fields one L)."""
    problems = []
    missing = [f for f in REQUIRED_FIELDS if f not in fields]
    if missing:
        problems.append(f"required fields missing: {', '.join(missing)}")
    symbols: dict[str, tuple[int, str]] = {}
    for name, shape in fields.items():
        spec = FIELDS.get(name)
        if any(int(s) < 0 for s in shape):
            problems.append(f"field {name}: negative dimension in shape {list(shape)}")
            continue
        if spec is None:
            continue
        if len(spec.shape) != len(shape):
            problems.append(
                f"field {name}: per-step shape {list(shape)} should have {len(spec.shape)} "
                f"dimension(s) ({', '.join(map(str, spec.shape)) or 'scalar'})"
            )
            continue
        for want, got in zip(spec.shape, shape):
            if isinstance(want, int):
                if int(got) != want:
                    problems.append(f"field {name}: per-step shape {list(shape)}, expected "
                                    f"{list(spec.shape)}")  # fmt: skip
            elif want in symbols and symbols[want][0] != int(got):
                first = symbols[want]
                problems.append(
                    f"field {name}: {want} = {got} disagrees with {want} = {first[0]} of {first[1]}"
                )
            else:
                symbols.setdefault(want, (int(got), name))
    return problems
