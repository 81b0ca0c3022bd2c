"""Captions for label-only motion clips (content x style), from templates.

``pmg/assets/caption_templates.toml`` holds the sentence frames, neutral subjects, the
verb phrases of every content label, the subject and manner phrases of every style
label, the left/right word swaps and a small part-of-speech lexicon. For one clip,
:func:`make_captions` fills the frames with every combination, then picks ``count``
distinct, varied captions with a random generator seeded by the clip id (SHA-256, so
the same id always gets the same captions, on any machine and Python). A mirrored clip
gets the captions of its original with the side words swapped (:func:`mirror_text`), the
way HumanML3D builds its mirrored texts.

Example (``dataset-2_wave-left-hand_elderly_003``)::

    someone waves with the left hand in an elderly way
    an old person raises the left hand and waves
    a person waves the left hand stiffly like an old person
"""

from __future__ import annotations

import hashlib
import itertools
import random
import re
import tomllib
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import resources
from pathlib import Path

__all__ = [
    "CaptionError",
    "Templates",
    "load_templates",
    "make_captions",
    "mirror_text",
    "mirror_label",
    "tokens",
    "text_line",
    "vocabulary",
]

_SLOT = re.compile(r"\{(\w+)\}")
_WORD = re.compile(r"[A-Za-z]+(?:-[A-Za-z]+)*")


class CaptionError(KeyError):
    """Unknown label or malformed template file."""

    def __str__(self) -> str:  # KeyError quotes its message otherwise
        return str(self.args[0]) if self.args else ""


@dataclass
class Style:
    subjects: list[str]
    manners: list[str]
    plain: bool = False


@dataclass
class Templates:
    frames: list[str]
    plain_frame: str
    subjects: list[str]
    contents: dict[str, list[str]]
    styles: dict[str, Style]
    swap: dict[str, str]
    pos: dict[str, str] = field(default_factory=dict)
    path: str = ""

    def style(self, label: str) -> Style:
        try:
            return self.styles[label]
        except KeyError:
            raise CaptionError(f"unknown style label {label!r} (known: {', '.join(sorted(self.styles))}; "
                               f"add it to {self.path})") from None

    def actions(self, label: str) -> list[str]:
        try:
            return self.contents[label]
        except KeyError:
            raise CaptionError(f"unknown content label {label!r} (known: {', '.join(sorted(self.contents))}; "
                               f"add it to {self.path})") from None


def _default_path() -> Path:
    return Path(str(resources.files("pmg") / "assets" / "caption_templates.toml"))


def load_templates(path: str | Path | None = None) -> Templates:
    """Read a template file (default: the bundled ``caption_templates.toml``)."""
    return _load(str(path) if path is not None else str(_default_path()))


@lru_cache(maxsize=8)
def _load(path: str) -> Templates:
    try:
        doc = tomllib.loads(Path(path).read_text("utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise CaptionError(f"{path}: {e}") from e

    def strlist(v, where: str) -> list[str]:
        if not isinstance(v, list) or not all(isinstance(s, str) for s in v):
            raise CaptionError(f"{path}: {where} must be a list of strings")
        return [s.strip() for s in v]

    frames = strlist(doc.get("frames"), "frames")
    for f in frames + [doc.get("plain_frame", "")]:
        bad = set(_SLOT.findall(f)) - {"subject", "style_subject", "action", "manner"}
        if bad:
            raise CaptionError(f"{path}: frame {f!r} has unknown slot(s) {sorted(bad)}")
    contents = {k: strlist(v.get("actions"), f"content.{k}.actions") for k, v in doc.get("content", {}).items()}
    for k, v in contents.items():
        if not v:
            raise CaptionError(f"{path}: content.{k}.actions is empty")
    raw_styles = doc.get("style", {})
    styles: dict[str, Style] = {}
    for k, v in raw_styles.items():
        src = v
        if "same_as" in v:
            src = raw_styles.get(v["same_as"])
            if src is None or "same_as" in src:
                raise CaptionError(f"{path}: style.{k}.same_as must name a style with its own phrases")
        st = Style(subjects=strlist(src.get("subjects", []), f"style.{k}.subjects"),
                   manners=strlist(src.get("manners", []), f"style.{k}.manners"),
                   plain=bool(src.get("plain", False)))
        if not (st.subjects or st.manners or st.plain):
            raise CaptionError(f"{path}: style.{k} has no subjects, manners or plain = true")
        styles[k] = st
    swap: dict[str, str] = {}
    for pair in doc.get("mirror", {}).get("swap", []):
        a, b = pair
        swap[a], swap[b] = b, a
    pos = {w: tag for tag, words in doc.get("pos", {}).items() for w in words}
    return Templates(frames=frames, plain_frame=str(doc.get("plain_frame", "{subject} {action}")),
                     subjects=strlist(doc.get("subjects"), "subjects"), contents=contents,
                     styles=styles, swap=swap, pos=pos, path=path)


# ---------------------------------------------------------------------------------------


def _seed(clip_id: str) -> int:
    return int.from_bytes(hashlib.sha256(clip_id.encode("utf-8")).digest()[:8], "little")


def _fill(frame: str, values: dict[str, str]) -> str:
    return " ".join(_SLOT.sub(lambda m: values[m.group(1)], frame).split())


def candidates(content: str, style: str, templates: Templates | None = None) -> list[tuple[str, tuple]]:
    """Every caption the templates can make for (content, style), each with the key
    (frame index, action, style phrase) used to spread the picks. Sorted, no repeats."""
    t = templates or load_templates()
    actions = t.actions(content)
    st = t.style(style)
    frames = list(t.frames) + ([t.plain_frame] if st.plain else [])
    out: dict[str, tuple] = {}
    for fi, frame in enumerate(frames):
        slots = set(_SLOT.findall(frame))
        if "style_subject" in slots and not st.subjects:
            continue
        if "manner" in slots and not st.manners:
            continue
        subj = st.subjects if "style_subject" in slots else [""]
        plain_subj = t.subjects if "subject" in slots else [""]
        manners = st.manners if "manner" in slots else [""]
        for a, ss, s, m in itertools.product(actions, subj, plain_subj, manners):
            text = _fill(frame, {"action": a, "style_subject": ss, "subject": s, "manner": m})
            out.setdefault(text, (fi, a, ss or m, s))
    return sorted(out.items())


def make_captions(content: str, style: str, clip_id: str, count: int = 3, *, mirrored: bool = False,
                  templates: Templates | None = None) -> list[str]:
    """``count`` distinct captions for a clip (fewer only if the templates cannot make
    that many). Deterministic in ``clip_id``. With ``mirrored``, ``clip_id`` is the
    original clip's id and the captions are its captions with left and right swapped."""
    t = templates or load_templates()
    cands = candidates(content, style, t)
    rng = random.Random(_seed(clip_id))
    order = list(range(len(cands)))
    rng.shuffle(order)
    uses: dict = {}
    picked: list[str] = []
    remaining = order
    while remaining and len(picked) < count:
        # the least used frame, then action, then style phrase, then subject; ties: shuffled order
        def cost(i):
            fi, a, sp, s = cands[i][1]
            return (uses.get(("f", fi), 0), uses.get(("a", a), 0), uses.get(("p", sp), 0), uses.get(("s", s), 0))
        best = min(remaining, key=cost)  # min keeps the first (shuffled) among ties
        fi, a, sp, s = cands[best][1]
        for k in (("f", fi), ("a", a), ("p", sp), ("s", s)):
            uses[k] = uses.get(k, 0) + 1
        picked.append(cands[best][0])
        remaining = [i for i in remaining if i != best]
    if mirrored:
        picked = [mirror_text(c, t) for c in picked]
    return picked


def mirror_text(text: str, templates: Templates | None = None) -> str:
    """Swap the side words (left <-> right, ...) of a caption, keeping capitals."""
    t = templates or load_templates()

    def sub(m: re.Match) -> str:
        w = m.group(0)
        r = t.swap.get(w.lower())
        if r is None:
            return w
        if w.isupper():
            return r.upper()
        if w[0].isupper():
            return r[0].upper() + r[1:]
        return r

    return re.sub(r"[A-Za-z]+", sub, text)


def mirror_label(label: str, templates: Templates | None = None) -> str:
    """A content label with its side swapped (``wave-left-hand`` -> ``wave-right-hand``)."""
    t = templates or load_templates()
    return "-".join(t.swap.get(p, p) for p in label.split("-"))


def tokens(text: str, templates: Templates | None = None) -> list[str]:
    """HumanML3D-style ``word/POS`` tokens: lower-case words (not lemmatised), POS from
    the template file's lexicon, ``ADV`` for other ``-ly`` words, else ``OTHER``."""
    t = templates or load_templates()
    out = []
    for w in re.findall(r"[a-z]+", text.lower()):
        tag = t.pos.get(w) or ("ADV" if w.endswith("ly") else "OTHER")
        out.append(f"{w}/{tag}")
    return out


def text_line(caption: str, templates: Templates | None = None, start: float = 0.0, end: float = 0.0) -> str:
    """One line of a HumanML3D ``texts/<id>.txt``: ``caption#tokens#from#to``."""
    return f"{caption}#{' '.join(tokens(caption, templates))}#{start:.1f}#{end:.1f}"


def vocabulary(templates: Templates | None = None) -> dict:
    """Everything the templates can say: {"contents": {label: [actions]}, "styles":
    {label: {"subjects": [...], "manners": [...], "plain": bool}}, "subjects": [...],
    "frames": [...], "words": sorted words}."""
    t = templates or load_templates()
    words: set[str] = set()
    phrases = list(t.subjects) + [a for v in t.contents.values() for a in v]
    phrases += [p for s in t.styles.values() for p in s.subjects + s.manners]
    for p in phrases + [mirror_text(p, t) for p in phrases]:
        words.update(re.findall(r"[a-z]+", p.lower()))
    for f in t.frames + [t.plain_frame]:
        words.update(re.findall(r"[a-z]+", _SLOT.sub(" ", f).lower()))
    return {
        "contents": {k: list(v) for k, v in t.contents.items()},
        "styles": {k: {"subjects": s.subjects, "manners": s.manners, "plain": s.plain} for k, s in t.styles.items()},
        "subjects": list(t.subjects),
        "frames": list(t.frames) + [t.plain_frame + "  (plain styles only)"],
        "words": sorted(words),
    }
