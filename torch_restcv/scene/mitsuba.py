"""Mitsuba 3 XML scene files -> Mitsuba-style scene dicts (the structure ``mi.load_dict`` takes).

The dict is then built by :func:`torch_restcv.scene.loader.build_scene`, the same code that loads plain
dicts, so XML and dicts behave identically. Differences from ``mi.load_dict`` input: every transform is a
(4, 4) nested list, and ``filename`` strings are resolved to absolute paths.

Reproduced from Mitsuba's ``src/core/xml.cpp``:
  * ``<default name value>`` and ``$name`` substitution in every attribute; parameters passed to
    :func:`xml_to_dict` (like ``mi.load_file(path, spp=4)``) win over ``<default>``; a ``$name`` left
    unresolved is an error.
  * ``<transform>`` ops compose in document order, each applied after the previous: ``M = op @ M``.
    ``translate``/``scale`` take ``x y z`` or ``value`` (1 or 3 numbers), ``rotate`` an axis (``x y z`` or
    ``value``) and ``angle`` in degrees, ``matrix`` 16 (or 9) numbers row-major, ``lookat`` ``origin``
    ``target`` [``up``].
  * ``<rgb value="a, b, c">`` (or one value) -> ``{"type": "rgb", "value": [a, b, c]}``; ``<spectrum value="x">``
    -> ``{"type": "spectrum", "value": x}``, ``<spectrum value="400:0.1, 500:0.5">`` (or ``filename`` of a
    ``.spd`` file) -> ``{"type": "spectrum", "value": [[400, 0.1], [500, 0.5]]}``; a spectrum plugin
    ``<spectrum type="d65" name="radiance">...</spectrum>`` -> ``{"type": "d65", ...}`` (its parameters); ``<ref id>`` -> ``{"type": "ref", "id": ...}``; ``<include>``
    and ``<path>`` are supported; version < 2.0.0 files get the camelCase -> snake_case upgrade.

Errors are :class:`~torch_restcv.errors.SceneError` naming the file, the line and the element.
"""
from __future__ import annotations

import re
import xml.parsers.expat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import SceneError
from .transforms import look_at, rotate, scale, translate

__all__ = ["xml_to_dict", "parse_xml", "Location"]

#: Tags of objects (plugins) and where their children go in the dict.
_OBJECT_TAGS = {"scene", "shape", "bsdf", "emitter", "sensor", "film", "sampler", "rfilter", "integrator",
                "texture", "medium", "phase", "volume"}
_PROPERTY_TAGS = {"boolean", "integer", "float", "string", "rgb", "spectrum", "point", "vector", "transform"}
_TRANSFORM_OPS = {"translate", "rotate", "scale", "matrix", "lookat"}
_MAX_INCLUDE_DEPTH = 15


class Location(str):
    """An element's location as text (``"scene.xml: line 12: <shape type=\"ply\">"``) that also keeps the
    file and line, so that warnings can point at the user's file (``warnings.warn_explicit``)."""

    file: str
    line: int

    def __new__(cls, text: str, file: str, line: int) -> "Location":
        obj = super().__new__(cls, text)
        obj.file, obj.line = file, line
        return obj


@dataclass
class _Node:
    tag: str
    attrs: dict[str, str]
    line: int
    file: Path
    children: list["_Node"] = field(default_factory=list)

    def describe(self) -> str:
        a = " ".join(f'{k}="{self.attrs[k]}"' for k in ("type", "name", "id") if k in self.attrs)
        return f"<{self.tag}{' ' + a if a else ''}>"

    def where(self) -> Location:
        return Location(f"{self.file.name}: line {self.line}: {self.describe()}", str(self.file), self.line)


def _parse_tree(path: Path) -> _Node:
    """Parse an XML file into a light tree that remembers line numbers (expat)."""
    try:
        data = path.read_bytes()
    except OSError as e:
        raise SceneError(f"{path}: cannot read XML file ({e.strerror})") from None
    parser = xml.parsers.expat.ParserCreate()
    root: list[_Node] = []
    stack: list[_Node] = []

    def start(tag, attrs):
        node = _Node(tag, dict(attrs), parser.CurrentLineNumber, path)
        (stack[-1].children if stack else root).append(node)
        stack.append(node)

    def end(tag):
        stack.pop()

    def text(s):
        if s.strip():
            where = stack[-1].where() if stack else path.name
            raise SceneError(f"{where}: line {parser.CurrentLineNumber}: unexpected text content {s.strip()[:40]!r}")

    parser.StartElementHandler, parser.EndElementHandler, parser.CharacterDataHandler = start, end, text
    try:
        parser.Parse(data, True)
    except xml.parsers.expat.ExpatError as e:
        raise SceneError(f"{path.name}: line {e.lineno}, col {e.offset}: malformed XML: "
                         f"{xml.parsers.expat.ErrorString(e.code)} ({path})") from None
    return root[0]


def _camel_to_snake(name: str) -> str:
    return re.sub(r"(?<=[a-z])([A-Z]+)", lambda m: "_" + m.group(1).lower(), name)


def _upgrade_v1(node: _Node) -> None:
    """Mitsuba 0.x/1.x files: camelCase parameter names -> snake_case, ``lookAt`` -> ``lookat``."""
    if node.tag == "lookAt":
        node.tag = "lookat"
    if node.tag != "default" and "name" in node.attrs:
        node.attrs["name"] = _camel_to_snake(node.attrs["name"])
    for ch in node.children:
        _upgrade_v1(ch)


def _floats(node: _Node, text: str, what: str) -> list[float]:
    try:
        return [float(t) for t in re.split(r"[,\s]+", text.strip()) if t]
    except ValueError:
        raise SceneError(f"{node.where()}: could not parse {what} {text!r} as numbers") from None


class _Converter:
    def __init__(self, path: Path, params: dict[str, Any]):
        self.path = path
        self.params: dict[str, str] = {k: _param_str(v) for k, v in params.items()}
        self.search: list[Path] = [path.parent]
        self.where: dict[int, str] = {}
        self.ids: dict[str, str] = {}       # id -> tag, gathered before conversion (refs may point forward)
        self.seen_ids: set[str] = set()
        self.counters: dict[str, int] = {}

    # -- attribute access with $param substitution -------------------------------------------------
    def attr(self, node: _Node, key: str, default: str | None = None, required: bool = True) -> str | None:
        if key not in node.attrs:
            if default is None and required:
                raise SceneError(f"{node.where()}: missing attribute '{key}'")
            return default
        return self.subst(node, node.attrs[key])

    def subst(self, node: _Node, value: str) -> str:
        if "$" not in value:
            return value
        for k in sorted(self.params, key=len, reverse=True):
            value = value.replace("$" + k, self.params[k])
        if "$" in value:
            missing = re.findall(r"\$(\w+)", value)
            raise SceneError(f"{node.where()}: undefined parameter {', '.join('$' + m for m in missing)} "
                             f"(no <default name=...> before it, and not passed to load_scene)")
        return value

    def check_attrs(self, node: _Node, allowed: set[str]) -> None:
        extra = set(node.attrs) - allowed
        if extra:
            raise SceneError(f"{node.where()}: unexpected attribute(s) {sorted(extra)} (allowed: {sorted(allowed)})")

    # -- files -------------------------------------------------------------------------------------
    def resolve(self, filename: str) -> str:
        p = Path(filename).expanduser()
        if p.is_absolute():
            return str(p)
        for d in self.search:
            if (d / p).exists():
                return str((d / p).resolve())
        return str((self.search[0] / p).resolve()) if self.search else str(p.resolve())

    def add_search_path(self, folder: str) -> bool:
        """``<path value>``: search ``folder`` (relative: to the scene file) first; False if it is missing."""
        p = Path(self.resolve(folder))
        if not p.is_dir():
            return False
        if p not in self.search:
            self.search.insert(0, p)
        return True

    def gather_ids(self, node: _Node, depth: int = 0) -> None:
        plugin = node.tag in _OBJECT_TAGS or (node.tag == "spectrum" and "type" in node.attrs)
        if plugin and "id" in node.attrs and "$" not in node.attrs["id"]:
            self.ids[node.attrs["id"]] = node.tag
        if node.tag == "path" and "$" not in node.attrs.get("value", "$"):
            self.add_search_path(node.attrs["value"])
        if node.tag == "include" and "filename" in node.attrs and depth < _MAX_INCLUDE_DEPTH:
            p = Path(self.resolve(node.attrs["filename"]))
            if p.is_file():
                try:
                    self.gather_ids(_parse_tree(p), depth + 1)
                except SceneError:
                    pass  # reported properly when the include is converted
        for ch in node.children:
            self.gather_ids(ch, depth)

    # -- conversion --------------------------------------------------------------------------------
    def convert_root(self, root: _Node) -> dict[str, Any]:
        if root.tag != "scene":
            raise SceneError(f"{root.where()}: the root element must be <scene>, got <{root.tag}>")
        version = root.attrs.get("version")
        if version is None:
            raise SceneError(f"{root.where()}: missing version attribute (Mitsuba 3 requires e.g. version=\"3.0.0\")")
        try:
            ver = tuple(int(v) for v in version.split("."))
        except ValueError:
            raise SceneError(f"{root.where()}: could not parse version {version!r}") from None
        if ver < (2, 0, 0):
            _upgrade_v1(root)
        self.gather_ids(root)
        out: dict[str, Any] = {"type": "scene"}
        self.where[id(out)] = root.where()
        self.fill_scene(root, out, depth=0)
        return out

    def fill_scene(self, root: _Node, out: dict[str, Any], depth: int) -> None:
        for ch in root.children:
            if ch.tag == "default":
                self.default(ch)
            elif ch.tag == "include":
                self.include(ch, out, depth)
            elif ch.tag == "path":
                self.check_attrs(ch, {"value"})
                if not self.add_search_path(self.attr(ch, "value")):
                    raise SceneError(f"{ch.where()}: folder '{self.resolve(self.attr(ch, 'value'))}' not found")
            elif ch.tag in _OBJECT_TAGS or (ch.tag == "spectrum" and "type" in ch.attrs):
                # (a spectrum plugin with an id, referenced by <ref>, as Mitsuba 3 allows)
                obj = self.object(ch)
                key = obj.pop("id", None) or self.auto_key(ch.tag)
                if key in out:
                    raise SceneError(f"{ch.where()}: duplicate id '{key}'")
                out[key] = obj
            elif ch.tag == "ref":
                raise SceneError(f"{ch.where()}: <ref> cannot appear directly in <scene>")
            else:
                self.unknown(ch)

    def auto_key(self, tag: str) -> str:
        n = self.counters.get(tag, 0)
        self.counters[tag] = n + 1
        return f"{tag}_{n:03d}"

    def unknown(self, node: _Node):
        if node.tag in _PROPERTY_TAGS or node.tag == "ref":
            raise SceneError(f"{node.where()}: property <{node.tag}> cannot appear here")
        if node.tag in _TRANSFORM_OPS:
            raise SceneError(f"{node.where()}: transform operations can only occur in a <transform>")
        hint = f" (Mitsuba's element names are lower case: <{node.tag.lower()}>)" \
            if node.tag.lower() in _OBJECT_TAGS | _PROPERTY_TAGS | {"ref", "default", "include", "path"} else ""
        raise SceneError(f"{node.where()}: unknown element <{node.tag}>{hint}")

    def default(self, node: _Node) -> None:
        self.check_attrs(node, {"name", "value"})
        name = self.attr(node, "name")
        if not name:
            raise SceneError(f"{node.where()}: <default> needs a non-empty name")
        value = self.attr(node, "value", default="")
        self.params.setdefault(name, value)

    def include(self, node: _Node, out: dict[str, Any], depth: int) -> None:
        self.check_attrs(node, {"filename"})
        p = Path(self.resolve(self.attr(node, "filename")))
        if not p.is_file():
            raise SceneError(f"{node.where()}: included file '{p}' not found")
        if depth >= _MAX_INCLUDE_DEPTH:
            raise SceneError(f"{node.where()}: <include> nested more than {_MAX_INCLUDE_DEPTH} levels")
        sub = _parse_tree(p)
        if sub.tag == "scene":
            self.fill_scene(sub, out, depth + 1)
        else:
            obj = self.object(sub)
            out[obj.pop("id", None) or self.auto_key(sub.tag)] = obj

    def object(self, node: _Node) -> dict[str, Any]:
        """Convert a plugin element (``<shape>``, ``<bsdf>``, ...) into a dict."""
        self.check_attrs(node, {"type", "id", "name"})
        typ = self.attr(node, "type")
        obj: dict[str, Any] = {"type": typ}
        self.where[id(obj)] = node.where()
        if "id" in node.attrs:
            oid = self.attr(node, "id")
            if oid in self.seen_ids:
                raise SceneError(f"{node.where()}: duplicate id '{oid}'")
            self.seen_ids.add(oid)
            obj["id"] = oid
        for ch in node.children:
            if ch.tag == "default":
                self.default(ch)
                continue
            key, value = self.child(ch, node)
            if key is None:
                continue
            if key in obj:
                if ch.tag in _OBJECT_TAGS or ch.tag == "ref":
                    i = 1
                    while f"{key}_{i}" in obj:
                        i += 1
                    key = f"{key}_{i}"
                else:
                    raise SceneError(f"{ch.where()}: parameter '{key}' given twice in {node.describe()}")
            obj[key] = value
        return obj

    def child(self, ch: _Node, parent: _Node) -> tuple[str | None, Any]:
        tag = ch.tag
        if tag in _OBJECT_TAGS:
            if tag == "scene":
                raise SceneError(f"{ch.where()}: <scene> cannot be nested")
            obj = self.object(ch)
            name = self.attr(ch, "name", required=False)
            if name is None and tag == "texture":
                raise SceneError(f"{ch.where()}: a nested <texture> needs a name attribute (e.g. name=\"reflectance\")")
            return name or tag, obj
        if tag == "ref":
            self.check_attrs(ch, {"id", "name"})
            rid = self.attr(ch, "id")
            if rid not in self.ids:
                raise SceneError(f"{ch.where()}: unresolved reference: no object with id '{rid}' in {self.path.name}")
            ref = {"type": "ref", "id": rid}
            self.where[id(ref)] = ch.where()
            return self.attr(ch, "name", required=False) or self.ids[rid], ref
        if tag == "spectrum" and "type" in ch.attrs:
            # A spectrum plugin (``<spectrum type="d65" name="radiance">`` with parameters), as Mitsuba 3 reads it.
            return self.attr(ch, "name"), self.object(ch)
        if tag in _PROPERTY_TAGS:
            return self.attr(ch, "name"), self.prop(ch)
        if tag == "include":
            raise SceneError(f"{ch.where()}: <include> is only supported directly inside <scene>")
        self.unknown(ch)
        return None, None

    def prop(self, node: _Node) -> Any:
        tag = node.tag
        if tag == "transform":
            self.check_attrs(node, {"name"})
            return self.transform(node).tolist()
        if node.children:
            raise SceneError(f"{node.where()}: property <{tag}> cannot have children")
        if tag == "boolean":
            self.check_attrs(node, {"name", "value"})
            v = self.attr(node, "value").strip().lower()
            if v not in ("true", "false"):
                raise SceneError(f"{node.where()}: boolean value must be 'true' or 'false', got {v!r}")
            return v == "true"
        if tag == "integer":
            self.check_attrs(node, {"name", "value"})
            v = self.attr(node, "value").strip()
            try:
                return int(v)
            except ValueError:
                raise SceneError(f"{node.where()}: could not parse integer value {v!r}") from None
        if tag == "float":
            self.check_attrs(node, {"name", "value"})
            v = self.attr(node, "value").strip()
            try:
                return float(v)
            except ValueError:
                raise SceneError(f"{node.where()}: could not parse floating point value {v!r}") from None
        if tag == "string":
            self.check_attrs(node, {"name", "value"})
            v = self.attr(node, "value", default="")
            return self.resolve(v) if self.attr(node, "name") == "filename" else v
        if tag == "rgb":
            self.check_attrs(node, {"name", "value"})
            vals = _floats(node, self.attr(node, "value"), "rgb value")
            if len(vals) == 1:
                vals = vals * 3
            if len(vals) != 3:
                raise SceneError(f"{node.where()}: <rgb> needs one or three values, got {len(vals)}")
            return {"type": "rgb", "value": vals}
        if tag == "spectrum":
            self.check_attrs(node, {"name", "value", "filename"})
            if "filename" in node.attrs:
                if "value" in node.attrs:
                    raise SceneError(f"{node.where()}: give either 'value' or 'filename', not both")
                return {"type": "spectrum", "value": self.spectrum_file(node, self.resolve(self.attr(node, "filename")))}
            text = self.attr(node, "value")
            if ":" in text:
                return {"type": "spectrum", "value": self.spectrum_pairs(node, text)}
            vals = _floats(node, text, "spectrum value")
            if len(vals) != 1:
                raise SceneError(f"{node.where()}: <spectrum value> must be one number or wavelength:value pairs, "
                                 f"got {len(vals)} numbers")
            return {"type": "spectrum", "value": vals[0]}
        if tag in ("point", "vector"):
            self.check_attrs(node, {"name", "value", "x", "y", "z"})
            if "value" in node.attrs:
                vals = _floats(node, self.attr(node, "value"), f"{tag} value")
                if len(vals) == 1:
                    vals = vals * 3
                if len(vals) != 3:
                    raise SceneError(f"{node.where()}: <{tag} value> needs 1 or 3 numbers, got {len(vals)}")
                return vals
            return [self.number(node, c, 0.0) for c in "xyz"]
        raise SceneError(f"{node.where()}: unsupported property <{tag}>")  # pragma: no cover

    def spectrum_pairs(self, node: _Node, text: str) -> list[list[float]]:
        """``"400:0.1, 500:0.5"`` -> ``[[400, 0.1], [500, 0.5]]`` (Mitsuba's dict form), wavelengths increasing."""
        pairs = []
        for tok in (t for t in re.split(r"[,\s]+", text.strip()) if t):
            parts = tok.split(":")
            try:
                if len(parts) != 2:
                    raise ValueError
                pairs.append([float(parts[0]), float(parts[1])])
            except ValueError:
                raise SceneError(f"{node.where()}: invalid spectrum entry {tok!r} (expected wavelength:value)") from None
        return self.check_pairs(node, pairs)

    def spectrum_file(self, node: _Node, filename: str) -> list[list[float]]:
        """A ``.spd`` file: one ``wavelength value`` pair per line, ``#`` comments."""
        try:
            lines = Path(filename).read_text().splitlines()
        except OSError as e:
            raise SceneError(f"{node.where()}: cannot read spectrum file '{filename}' ({e.strerror})") from None
        pairs = []
        for i, line in enumerate(lines, 1):
            if not line.strip() or line.lstrip().startswith("#"):
                continue
            toks = line.split()
            try:
                if len(toks) != 2:
                    raise ValueError
                pairs.append([float(toks[0]), float(toks[1])])
            except ValueError:
                raise SceneError(f"{node.where()}: {filename}: line {i}: expected 'wavelength value', got {line!r}") from None
        return self.check_pairs(node, pairs)

    @staticmethod
    def check_pairs(node: _Node, pairs: list[list[float]]) -> list[list[float]]:
        if len(pairs) < 2:
            raise SceneError(f"{node.where()}: a spectrum needs at least two wavelength:value pairs, got {len(pairs)}")
        w = [p[0] for p in pairs]
        if any(b <= a for a, b in zip(w, w[1:])):
            raise SceneError(f"{node.where()}: spectrum wavelengths must be strictly increasing, got {w}")
        if not np.isfinite(np.asarray(pairs)).all():
            raise SceneError(f"{node.where()}: spectrum contains NaN/Inf values")
        return pairs

    def number(self, node: _Node, key: str, default: float) -> float:
        v = self.attr(node, key, required=False)
        if v is None or v.strip() == "":
            return default
        try:
            return float(v)
        except ValueError:
            raise SceneError(f"{node.where()}: could not parse {key}={v!r} as a number") from None

    def xyz(self, node: _Node, default: float) -> list[float]:
        if "value" in node.attrs:
            if any(k in node.attrs for k in "xyz"):
                raise SceneError(f"{node.where()}: can't mix 'value' and 'x'/'y'/'z' attributes")
            vals = _floats(node, self.attr(node, "value"), "value")
            if len(vals) == 1:
                vals = vals * 3
            if len(vals) != 3:
                raise SceneError(f"{node.where()}: 'value' must have exactly 1 or 3 numbers, got {len(vals)}")
            return vals
        return [self.number(node, c, default) for c in "xyz"]

    def transform(self, node: _Node) -> np.ndarray:
        m = np.eye(4)
        for op in node.children:
            tag = op.tag
            if tag not in _TRANSFORM_OPS:
                raise SceneError(f"{op.where()}: a <transform> can only contain translate/rotate/scale/matrix/lookat")
            try:
                if tag == "translate":
                    self.check_attrs(op, {"x", "y", "z", "value"})
                    t = translate(self.xyz(op, 0.0))
                elif tag == "scale":
                    self.check_attrs(op, {"x", "y", "z", "value"})
                    t = scale(self.xyz(op, 1.0))
                elif tag == "rotate":
                    self.check_attrs(op, {"x", "y", "z", "value", "angle"})
                    self.attr(op, "angle")  # required
                    t = rotate(self.xyz(op, 0.0), self.number(op, "angle", 0.0))
                elif tag == "matrix":
                    self.check_attrs(op, {"value"})
                    vals = _floats(op, self.attr(op, "value"), "matrix value")
                    if len(vals) == 16:
                        t = np.asarray(vals, dtype=np.float64).reshape(4, 4)
                    elif len(vals) == 9:
                        t = np.eye(4)
                        t[:3, :3] = np.asarray(vals, dtype=np.float64).reshape(3, 3)
                    else:
                        raise SceneError(f"{op.where()}: matrix needs 16 (or 9) numbers, got {len(vals)}")
                else:
                    self.check_attrs(op, {"origin", "target", "up"})
                    o = self.vec3(op, "origin")
                    tg = self.vec3(op, "target")
                    up = self.vec3(op, "up") if "up" in op.attrs else [0.0, 0.0, 0.0]
                    if np.dot(up, up) == 0:
                        up = _any_orthogonal(np.asarray(tg) - np.asarray(o))
                    t = look_at(o, tg, up)
            except ValueError as e:
                raise SceneError(f"{op.where()}: {e}") from None
            if not np.isfinite(t).all():
                raise SceneError(f"{op.where()}: transform contains NaN/Inf values")
            m = t @ m
        return m

    def vec3(self, node: _Node, key: str) -> list[float]:
        vals = _floats(node, self.attr(node, key), key)
        if len(vals) != 3:
            raise SceneError(f"{node.where()}: '{key}' must have exactly 3 numbers, got {len(vals)}")
        return vals


def _any_orthogonal(d: np.ndarray) -> list[float]:
    """A unit vector orthogonal to ``d`` (Mitsuba's ``coordinate_system``, Duff et al. 2017)."""
    n = d / np.linalg.norm(d) if np.linalg.norm(d) > 0 else np.array([0.0, 0.0, 1.0])
    sign = 1.0 if n[2] >= 0 else -1.0
    a = -1.0 / (sign + n[2])
    b = n[0] * n[1] * a
    return [1.0 + sign * n[0] * n[0] * a, sign * b, -sign * n[0]]


def _param_str(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    return str(v)


def parse_xml(path: str | Path, params: dict[str, Any] | None = None) -> tuple[dict[str, Any], dict[int, str]]:
    """Convert a Mitsuba 3 XML file; returns ``(scene_dict, where)``.

    ``where`` maps ``id()`` of each object dict to its location ("scene.xml: line 12: <shape type="ply">"),
    so that the dict loader can name the element in its errors.
    """
    path = Path(path).expanduser().resolve()
    if not path.is_file():
        raise SceneError(f"{path}: scene file does not exist")
    conv = _Converter(path, dict(params or {}))
    root = _parse_tree(path)
    return conv.convert_root(root), conv.where


def xml_to_dict(path: str | Path, **params: Any) -> dict[str, Any]:
    """A Mitsuba 3 XML file as a Mitsuba-style scene dict (see module docstring). ``params`` substitute
    ``$name`` like ``mi.load_file(path, **params)``."""
    return parse_xml(path, params)[0]
