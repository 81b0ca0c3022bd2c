"""BVH motion files: parsing, forward kinematics, resampling, joint maps.

A general reader for Biovision Hierarchy files (plain or gzip-compressed) and the
pieces that turn one into the 22 HumanML3D joints in metres, +Y up, at 20 fps:

- :func:`load_bvh` / :func:`parse_bvh` read the HIERARCHY (ROOT / JOINT / End Site,
  OFFSET, CHANNELS with any order of the six channel names) and the MOTION block
  (``Frames:``, ``Frame Time:``, one line of numbers per frame). Malformed input raises
  :class:`BvhError`, whose message starts with ``<file>:<line>:``.
- :meth:`Bvh.forward_kinematics` gives global positions of every joint (and optionally
  End Sites). Each joint's local rotation is the product of its rotation channels'
  elemental rotations *in the order the channels are listed*, Euler angles in degrees
  (``Zrotation Xrotation Yrotation`` -> ``R = Rz @ Rx @ Ry``), applied to column
  vectors: ``G_j = G_parent @ R_j``, ``P_j = P_parent + G_parent @ t_j``. The local
  translation ``t_j`` is the OFFSET, with position channels either replacing the OFFSET
  components they name (``"replace"``, the default: what Bandai Namco and most exporters
  that put position channels on every joint mean) or added to it (``"add"``).
- :func:`resample` changes the frame rate by **linear interpolation of joint positions**
  at ``t = k / fps_out`` (no frames are dropped or blended by index). From 30 fps to 20
  fps every second output frame is a source frame and the others are the 50/50 blend of
  two neighbours.
- :class:`JointMap` (TOML, ``pmg/assets/joint_maps/<name>.toml``) says, for each of the
  22 HumanML3D joints, which BVH joint it is (or an affine blend of several), the unit
  scale to metres and the axis convention; :func:`bvh_to_joints` chains all of it.
"""

from __future__ import annotations

import gzip
import math
import os
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = [
    "HML_JOINT_NAMES",
    "TARGET_FPS",
    "BvhError",
    "BvhJoint",
    "Bvh",
    "JointMap",
    "parse_bvh",
    "load_bvh",
    "effective_fps",
    "resample",
    "resample_length",
    "load_joint_map",
    "bvh_to_joints",
    "euler_to_matrix",
]

#: The 22 HumanML3D / SMPL body joints, in HumanML3D order (DESIGN.md section 2).
#: The keys of a joint-map file's ``[joints]`` table.
HML_JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck",
    "left_collar", "right_collar", "head", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist",
)

TARGET_FPS = 20.0

_CHANNELS = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
_CHANNEL_BY_LOWER = {c.lower(): c for c in _CHANNELS}


class BvhError(ValueError):
    """Malformed BVH or joint-map input. The message starts with ``file:line:``."""


@dataclass
class BvhJoint:
    """One node of the hierarchy. End Sites are joints with ``is_end_site`` and no channels."""

    name: str
    parent: int  # index into Bvh.joints, -1 for the root
    offset: np.ndarray  # (3,) float64, file units
    channels: tuple[str, ...] = ()
    channel_start: int = 0  # first column of this joint's channels in Bvh.motion
    is_end_site: bool = False
    line: int = 0  # line of the ROOT / JOINT / End Site keyword


@dataclass
class Bvh:
    """A parsed BVH file."""

    joints: list[BvhJoint]
    frame_time: float
    motion: np.ndarray  # (frames, channels) float64
    path: str = "<string>"

    # -- structure -------------------------------------------------------------------
    @property
    def num_frames(self) -> int:
        return int(self.motion.shape[0])

    @property
    def num_channels(self) -> int:
        return int(self.motion.shape[1])

    @property
    def fps(self) -> float:
        """The frame rate, from ``Frame Time`` (see :func:`effective_fps`)."""
        return effective_fps(self.frame_time)

    @property
    def joint_names(self) -> list[str]:
        """Names of the real joints (End Sites excluded), in file order."""
        return [j.name for j in self.joints if not j.is_end_site]

    def index(self, name: str) -> int:
        """Index in :attr:`joints` of the joint called ``name`` (KeyError if absent)."""
        for i, j in enumerate(self.joints):
            if j.name == name:
                return i
        raise KeyError(f"{self.path}: no joint named {name!r}; joints: {self.joint_names}")

    def channel(self, joint: str, channel: str) -> np.ndarray:
        """The values (frames,) of one channel of one joint."""
        j = self.joints[self.index(joint)]
        canon = _CHANNEL_BY_LOWER[channel.lower()]
        if canon not in j.channels:
            raise KeyError(f"{self.path}: joint {joint!r} has no channel {canon}")
        return self.motion[:, j.channel_start + j.channels.index(canon)]

    # -- kinematics ------------------------------------------------------------------
    def forward_kinematics(
        self,
        *,
        position_channels: str = "replace",
        include_end_sites: bool = False,
        return_rotations: bool = False,
    ):
        """Global joint positions, shape (frames, joints, 3), float64, file units and axes.

        ``joints`` are the real joints in file order (:attr:`joint_names`), followed by
        nothing else unless ``include_end_sites`` (then every node of :attr:`joints`, in
        file order). With ``return_rotations`` also returns the global rotation matrices
        (frames, joints, 3, 3) of the same nodes (an End Site has its parent's).
        """
        if position_channels not in ("replace", "add"):
            raise ValueError(f"position_channels must be 'replace' or 'add', not {position_channels!r}")
        F = self.num_frames
        n = len(self.joints)
        pos = np.zeros((F, n, 3))
        rot = np.zeros((F, n, 3, 3))
        for i, j in enumerate(self.joints):
            t = np.broadcast_to(j.offset, (F, 3)).copy()
            r_local = None
            for k, ch in enumerate(j.channels):
                v = self.motion[:, j.channel_start + k]
                axis = "XYZ".index(ch[0])
                if ch.endswith("position"):
                    if position_channels == "replace":
                        t[:, axis] = v
                    else:
                        t[:, axis] += v
                else:
                    e = _elemental(axis, np.deg2rad(v))
                    r_local = e if r_local is None else r_local @ e
            if r_local is None:
                r_local = np.broadcast_to(np.eye(3), (F, 3, 3))
            if j.parent < 0:
                pos[:, i] = t
                rot[:, i] = r_local
            else:
                gp = rot[:, j.parent]
                pos[:, i] = pos[:, j.parent] + np.einsum("fab,fb->fa", gp, t)
                rot[:, i] = gp @ r_local
        keep = [i for i, j in enumerate(self.joints) if include_end_sites or not j.is_end_site]
        if return_rotations:
            return pos[:, keep], rot[:, keep]
        return pos[:, keep]


# ---------------------------------------------------------------------------------------
# Rotations


def _elemental(axis: int, ang: np.ndarray) -> np.ndarray:
    """Rotation matrices (F, 3, 3) about one axis (0=X, 1=Y, 2=Z), angles in radians."""
    c, s = np.cos(ang), np.sin(ang)
    o, z = np.ones_like(ang), np.zeros_like(ang)
    if axis == 0:
        m = [[o, z, z], [z, c, -s], [z, s, c]]
    elif axis == 1:
        m = [[c, z, s], [z, o, z], [-s, z, c]]
    else:
        m = [[c, -s, z], [s, c, z], [z, z, o]]
    return np.stack([np.stack(row, -1) for row in m], -2)


def euler_to_matrix(angles_deg: Sequence[float] | np.ndarray, order: str) -> np.ndarray:
    """Matrix of Euler angles (degrees) applied in ``order`` as BVH does: ``"ZXY"`` ->
    ``Rz(a0) @ Rx(a1) @ Ry(a2)``. ``angles_deg`` is (..., len(order))."""
    a = np.deg2rad(np.asarray(angles_deg, dtype=np.float64))
    shape = a.shape[:-1]
    a = a.reshape(-1, a.shape[-1])
    m = np.broadcast_to(np.eye(3), (a.shape[0], 3, 3))
    for k, ax in enumerate(order.upper()):
        m = m @ _elemental("XYZ".index(ax), a[:, k])
    return m.reshape(*shape, 3, 3)


# ---------------------------------------------------------------------------------------
# Parsing


def _read_text(path: str | os.PathLike) -> str:
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise BvhError(f"{p}:0: cannot read file: {e.strerror or e}") from e
    if raw[:2] == b"\x1f\x8b":
        try:
            raw = gzip.decompress(raw)
        except (OSError, EOFError) as e:
            raise BvhError(f"{p}:0: corrupt gzip data: {e}") from e
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        return raw.decode("latin-1")


def load_bvh(path: str | os.PathLike) -> Bvh:
    """Read a BVH file; gzip is detected from the content (``.bvh.gz`` or not)."""
    return parse_bvh(_read_text(path), path=str(path))


class _Tokens:
    def __init__(self, lines: list[str], path: str):
        self.path = path
        self.toks: list[tuple[str, int]] = []
        self.lines = lines
        self.end = len(lines)
        for no, line in enumerate(lines, 1):
            if line.strip().upper() == "MOTION":
                self.toks.append(("MOTION", no))
                self.end = no
                break
            for t in line.replace("{", " { ").replace("}", " } ").split():
                self.toks.append((t, no))
        self.i = 0

    def err(self, msg: str, line: int | None = None) -> BvhError:
        if line is None:
            line = self.toks[self.i][1] if self.i < len(self.toks) else self.end
        return BvhError(f"{self.path}:{line}: {msg}")

    def peek(self) -> tuple[str, int] | None:
        return self.toks[self.i] if self.i < len(self.toks) else None

    def next(self, what: str) -> tuple[str, int]:
        if self.i >= len(self.toks):
            raise self.err(f"unexpected end of file, expected {what}", self.end)
        t = self.toks[self.i]
        self.i += 1
        return t

    def expect(self, word: str) -> int:
        t, no = self.next(repr(word))
        if t.upper() != word.upper():
            raise self.err(f"expected {word!r}, found {t!r}", no)
        return no

    def number(self, what: str) -> float:
        t, no = self.next(what)
        try:
            v = float(t)
        except ValueError:
            raise self.err(f"expected a number ({what}), found {t!r}", no) from None
        if not math.isfinite(v):
            raise self.err(f"{what} is not finite: {t!r}", no)
        return v

    def rest_of_line(self, line: int) -> list[str]:
        out = []
        while self.i < len(self.toks) and self.toks[self.i][1] == line and self.toks[self.i][0] != "{":
            out.append(self.toks[self.i][0])
            self.i += 1
        return out


def parse_bvh(text: str, path: str = "<string>") -> Bvh:
    """Parse BVH text. ``path`` only names the source in error messages."""
    lines = text.splitlines()
    tk = _Tokens(lines, path)
    tk.expect("HIERARCHY")
    joints: list[BvhJoint] = []
    nchan = [0]

    def parse_node(kind: str, parent: int, kw_line: int) -> None:
        if kind == "End":
            site_t, site_no = tk.next("'Site'")
            if site_t.upper() != "SITE":
                raise tk.err(f"expected 'Site' after 'End', found {site_t!r}", site_no)
            pname = joints[parent].name
            name = f"{pname}_EndSite"
        else:
            parts = tk.rest_of_line(kw_line)
            if not parts:
                raise tk.err(f"{kind} without a name", kw_line)
            name = " ".join(parts)
            if any(j.name == name and not j.is_end_site for j in joints):
                raise tk.err(f"duplicate joint name {name!r}", kw_line)
        tk.expect("{")
        me = len(joints)
        joints.append(BvhJoint(name=name, parent=parent, offset=np.zeros(3),
                               is_end_site=(kind == "End"), line=kw_line))
        seen_offset = False
        while True:
            t, no = tk.next("'}'")
            u = t.upper()
            if u == "}":
                break
            if u == "OFFSET":
                joints[me].offset = np.array([tk.number("OFFSET x"), tk.number("OFFSET y"),
                                              tk.number("OFFSET z")])
                seen_offset = True
            elif u == "CHANNELS":
                if kind == "End":
                    raise tk.err("End Site cannot have CHANNELS", no)
                cnt_t, cnt_no = tk.next("channel count")
                try:
                    cnt = int(cnt_t)
                except ValueError:
                    raise tk.err(f"expected a channel count, found {cnt_t!r}", cnt_no) from None
                if not 0 <= cnt <= 6:
                    raise tk.err(f"channel count must be 0..6, found {cnt}", cnt_no)
                chans = []
                for _ in range(cnt):
                    c, cno = tk.next("a channel name")
                    canon = _CHANNEL_BY_LOWER.get(c.lower())
                    if canon is None:
                        raise tk.err(f"unknown channel {c!r} (expected one of {', '.join(_CHANNELS)})", cno)
                    if canon in chans:
                        raise tk.err(f"channel {canon} listed twice", cno)
                    chans.append(canon)
                joints[me].channels = tuple(chans)
                joints[me].channel_start = nchan[0]
                nchan[0] += cnt
            elif u in ("JOINT", "END"):
                if kind == "End":
                    raise tk.err("End Site cannot have children", no)
                parse_node("JOINT" if u == "JOINT" else "End", me, no)
            elif u == "MOTION":
                raise tk.err(f"MOTION before the hierarchy of {name!r} was closed (missing '}}')", no)
            else:
                raise tk.err(f"unexpected {t!r} in {name!r} (expected OFFSET, CHANNELS, JOINT, End Site or '}}')", no)
        if not seen_offset:
            raise tk.err(f"{name!r} has no OFFSET", kw_line)

    t, no = tk.next("ROOT")
    if t.upper() != "ROOT":
        raise tk.err(f"expected ROOT, found {t!r}", no)
    parse_node("ROOT", -1, no)
    nxt = tk.peek()
    if nxt is not None and nxt[0].upper() == "ROOT":
        raise tk.err("several ROOTs are not supported", nxt[1])
    if nxt is None or nxt[0] != "MOTION":
        raise tk.err("expected MOTION after the hierarchy" + ("" if nxt is None else f", found {nxt[0]!r}"),
                     nxt[1] if nxt else tk.end)

    # ---- MOTION block
    motion_line = tk.end  # 1-based line number of "MOTION"
    li = motion_line  # 0-based index of the next line

    def next_nonempty() -> tuple[int, str]:
        nonlocal li
        while li < len(lines) and not lines[li].strip():
            li += 1
        if li >= len(lines):
            raise BvhError(f"{path}:{len(lines)}: unexpected end of file in the MOTION header")
        li += 1
        return li, lines[li - 1].strip()

    no, s = next_nonempty()
    if not s.lower().startswith("frames:"):
        raise BvhError(f"{path}:{no}: expected 'Frames: <count>', found {s[:40]!r}")
    try:
        nframes = int(s.split(":", 1)[1].strip())
    except ValueError:
        raise BvhError(f"{path}:{no}: bad frame count {s.split(':', 1)[1].strip()!r}") from None
    if nframes < 0:
        raise BvhError(f"{path}:{no}: negative frame count {nframes}")
    no, s = next_nonempty()
    if not s.lower().replace(" ", "").replace("\t", "").startswith("frametime:"):
        raise BvhError(f"{path}:{no}: expected 'Frame Time: <seconds>', found {s[:40]!r}")
    try:
        frame_time = float(s.split(":", 1)[1].strip())
    except ValueError:
        raise BvhError(f"{path}:{no}: bad frame time {s.split(':', 1)[1].strip()!r}") from None
    if not (frame_time > 0 and math.isfinite(frame_time)):
        raise BvhError(f"{path}:{no}: frame time must be positive, found {frame_time}")

    C = nchan[0]
    rows: list[str] = []
    row_lines: list[int] = []
    for k in range(li, len(lines)):
        s = lines[k].strip()
        if not s:
            continue
        rows.append(s)
        row_lines.append(k + 1)
    if len(rows) != nframes:
        where = row_lines[nframes] if len(rows) > nframes else (row_lines[-1] if row_lines else no)
        raise BvhError(f"{path}:{where}: 'Frames: {nframes}' but the file has {len(rows)} frame lines")
    motion = np.zeros((nframes, C))
    for k, s in enumerate(rows):
        vals = s.split()
        if len(vals) != C:
            raise BvhError(f"{path}:{row_lines[k]}: frame {k} has {len(vals)} values, the hierarchy has {C} channels")
        try:
            motion[k] = np.array(vals, dtype=np.float64)
        except ValueError:
            bad = next((v for v in vals if not _is_float(v)), vals[0])
            raise BvhError(f"{path}:{row_lines[k]}: frame {k}: not a number: {bad!r}") from None
    if not np.all(np.isfinite(motion)):
        k = int(np.nonzero(~np.all(np.isfinite(motion), axis=1))[0][0])
        raise BvhError(f"{path}:{row_lines[k]}: frame {k} has a non-finite value")
    return Bvh(joints=joints, frame_time=frame_time, motion=motion, path=path)


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


# ---------------------------------------------------------------------------------------
# Time


def effective_fps(frame_time: float, tol: float = 1e-3) -> float:
    """``1 / frame_time``, snapped to the nearest integer when within ``tol`` of it
    (``Frame Time: 0.0333333`` is 30 fps, not 30.0000300)."""
    fps = 1.0 / frame_time
    r = round(fps)
    return float(r) if r > 0 and abs(fps - r) <= tol * r else fps


def resample_length(frames: int, src_fps: float, dst_fps: float = TARGET_FPS) -> int:
    """Number of output frames :func:`resample` makes: the samples ``t = k / dst_fps``
    within the source's time span ``[0, (frames - 1) / src_fps]``."""
    if frames <= 0:
        return 0
    span = (frames - 1) / src_fps
    return int(math.floor(span * dst_fps + 1e-6)) + 1


def resample(x: np.ndarray, src_fps: float, dst_fps: float = TARGET_FPS) -> np.ndarray:
    """Resample along axis 0 by linear interpolation at ``t = k / dst_fps``.

    ``x`` is (frames, ...) (joint positions; do not use it on Euler angles). Output has
    :func:`resample_length` frames; the first equals the source's first frame.
    """
    x = np.asarray(x, dtype=np.float64)
    n = x.shape[0]
    m = resample_length(n, src_fps, dst_fps)
    if n == 0 or (m == n and abs(src_fps - dst_fps) < 1e-12):
        return x.copy()
    t = np.arange(m) * (src_fps / dst_fps)  # fractional source index
    i0 = np.clip(np.floor(t + 1e-9).astype(np.int64), 0, n - 1)
    i1 = np.minimum(i0 + 1, n - 1)
    w = np.clip(t - i0, 0.0, 1.0).reshape((m,) + (1,) * (x.ndim - 1))
    w[np.abs(w) < 1e-9] = 0.0
    return x[i0] * (1.0 - w) + x[i1] * w


# ---------------------------------------------------------------------------------------
# Joint maps

_AXIS_SHORTCUTS = {
    "y": ("x", "y", "z"),
    "+y": ("x", "y", "z"),
    "z": ("x", "z", "-y"),  # right-handed Z-up -> Y-up (rotation by -90 deg about X)
    "+z": ("x", "z", "-y"),
}


def _axes_matrix(axes: Sequence[str], where: str) -> np.ndarray:
    """3x3 matrix M with ``p_out = M @ p_in`` from ``axes`` = source axis (signed) of
    each output axis, e.g. ``["x", "z", "-y"]``."""
    if len(axes) != 3:
        raise BvhError(f"{where}: axes must have 3 entries, found {list(axes)}")
    m = np.zeros((3, 3))
    for row, a in enumerate(axes):
        a = str(a).strip().lower()
        sign = -1.0 if a.startswith("-") else 1.0
        a = a.lstrip("+-")
        if a not in ("x", "y", "z"):
            raise BvhError(f"{where}: bad axis {axes[row]!r} (use x, y, z with an optional sign)")
        m[row, "xyz".index(a)] = sign
    if abs(abs(np.linalg.det(m)) - 1.0) > 1e-9:
        raise BvhError(f"{where}: axes {list(axes)} do not form a basis")
    return m


@dataclass
class JointMap:
    """How one BVH skeleton becomes the 22 HumanML3D joints.

    ``sources[k]`` lists ``(bvh_joint_name, weight)`` pairs for HumanML3D joint ``k``;
    the position is ``sum(weight * position)`` (weights sum to 1). ``scale`` converts
    file units to metres, ``axes`` the file's axes to +Y up (see the joint-map docs).
    """

    name: str
    sources: list[list[tuple[str, float]]]
    scale: float = 1.0
    axes: tuple[str, str, str] = ("x", "y", "z")
    position_channels: str = "replace"
    description: str = ""
    path: str = ""
    notes: dict = field(default_factory=dict)

    @property
    def axes_matrix(self) -> np.ndarray:
        return _axes_matrix(self.axes, self.path or self.name)

    @property
    def mirrors(self) -> bool:
        """True when the axis conversion is a reflection (changes handedness)."""
        return bool(np.linalg.det(self.axes_matrix) < 0)

    def required_joints(self) -> list[str]:
        return sorted({n for src in self.sources for n, _ in src})

    def apply(self, bvh: Bvh, positions: np.ndarray | None = None) -> np.ndarray:
        """(frames, 22, 3) float64 positions in metres, +Y up, at the file's frame rate.

        ``positions`` may pass the result of ``bvh.forward_kinematics(include_end_sites=True)``
        to avoid recomputing it."""
        names = [j.name for j in bvh.joints]
        missing = [n for n in self.required_joints() if n not in names]
        if missing:
            raise BvhError(f"{bvh.path}:0: joint map {self.name!r} needs joints missing from the file: "
                           f"{', '.join(missing)} (the file has: {', '.join(bvh.joint_names)})")
        if positions is None:
            positions = bvh.forward_kinematics(position_channels=self.position_channels,
                                               include_end_sites=True)
        idx = {n: i for i, n in enumerate(names)}
        out = np.zeros((positions.shape[0], len(self.sources), 3))
        for k, src in enumerate(self.sources):
            for n, w in src:
                out[:, k] += w * positions[:, idx[n]]
        out = out @ self.axes_matrix.T
        return out * self.scale


def _map_path(name_or_path: str | os.PathLike) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return p
    res = resources.files("pmg") / "assets" / "joint_maps" / f"{name_or_path}.toml"
    return Path(str(res))


def load_joint_map(name_or_path: str | os.PathLike) -> JointMap:
    """Load a joint map: a bundled name (``"bandai_namco"``) or a path to a ``.toml``."""
    path = _map_path(name_or_path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise BvhError(f"{path}:0: cannot read joint map: {e.strerror or e}") from e
    try:
        doc = tomllib.loads(raw.decode("utf-8"))
    except tomllib.TOMLDecodeError as e:
        # tomllib's message ends with "(at line L, column C)"
        raise BvhError(f"{path}: {e}") from e
    return joint_map_from_dict(doc, str(path))


def joint_map_from_dict(doc: dict, where: str = "<joint map>") -> JointMap:
    """Build a :class:`JointMap` from the parsed TOML document (see the bundled maps)."""
    sk = doc.get("skeleton", {})
    if not isinstance(sk, dict):
        raise BvhError(f"{where}: [skeleton] must be a table")
    scale = float(sk.get("unit_scale", 1.0))
    if not scale > 0:
        raise BvhError(f"{where}: unit_scale must be positive, found {scale}")
    if "axes" in sk:
        axes = tuple(str(a) for a in sk["axes"])
    else:
        up = str(sk.get("up_axis", "y")).lower()
        if up not in _AXIS_SHORTCUTS:
            raise BvhError(f"{where}: up_axis must be 'y' or 'z' (or give 'axes'), found {up!r}")
        axes = _AXIS_SHORTCUTS[up]
    _axes_matrix(axes, where)
    pc = str(sk.get("position_channels", "replace"))
    if pc not in ("replace", "add"):
        raise BvhError(f"{where}: position_channels must be 'replace' or 'add', found {pc!r}")
    joints = doc.get("joints")
    if not isinstance(joints, dict):
        raise BvhError(f"{where}: missing [joints] table")
    unknown = [k for k in joints if k not in HML_JOINT_NAMES]
    if unknown:
        raise BvhError(f"{where}: unknown HumanML3D joint(s) {unknown}; expected names: {list(HML_JOINT_NAMES)}")
    missing = [k for k in HML_JOINT_NAMES if k not in joints]
    if missing:
        raise BvhError(f"{where}: [joints] lacks {missing}")
    sources: list[list[tuple[str, float]]] = []
    for k in HML_JOINT_NAMES:
        v = joints[k]
        if isinstance(v, str):
            sources.append([(v, 1.0)])
            continue
        if isinstance(v, dict) and "blend" in v:
            blend = v["blend"]
            if isinstance(blend, dict):
                pairs = [(str(n), float(w)) for n, w in blend.items()]
            else:
                try:
                    pairs = [(str(n), float(w)) for n, w in blend]
                except (TypeError, ValueError):
                    raise BvhError(f"{where}: joints.{k}.blend must be [[name, weight], ...] or {{name = weight}}") from None
            if not pairs:
                raise BvhError(f"{where}: joints.{k}.blend is empty")
            tot = sum(w for _, w in pairs)
            if abs(tot - 1.0) > 1e-6:
                raise BvhError(f"{where}: joints.{k}.blend weights sum to {tot}, not 1")
            sources.append(pairs)
            continue
        raise BvhError(f"{where}: joints.{k} must be a BVH joint name or {{ blend = [[name, weight], ...] }}")
    return JointMap(name=str(sk.get("name", Path(where).stem)), sources=sources, scale=scale,
                    axes=axes, position_channels=pc, description=str(sk.get("description", "")),
                    path=where, notes={k: v for k, v in sk.items()})


def bvh_to_joints(
    bvh: Bvh | str | os.PathLike,
    joint_map: JointMap | str | os.PathLike,
    fps: float = TARGET_FPS,
) -> np.ndarray:
    """BVH (object or path) -> (frames, 22, 3) float64 HumanML3D joints, metres, +Y up,
    resampled to ``fps`` (None keeps the file's rate)."""
    if not isinstance(bvh, Bvh):
        bvh = load_bvh(bvh)
    if not isinstance(joint_map, JointMap):
        joint_map = load_joint_map(joint_map)
    j = joint_map.apply(bvh)
    if fps is not None:
        j = resample(j, bvh.fps, fps)
    return j
