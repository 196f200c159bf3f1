"""Loading a robot: a description file read into URDF text (a plain URDF, a xacro file expanded, and
the refusal of xacro left in a plain URDF, which URDF parsers skip silently, dropping what it made),
and that text read (yourdfpy) into a :class:`~batchik.robots.Robot`: :func:`load_robot`, and
:func:`sub_robot` for the robot of some of a loaded robot's frames.

>>> xml = read_description(Path("arm.urdf.xacro"), package_dirs=["~/ws/src"])   # expanded URDF text

A ``.xacro`` file is expanded with the ``xacro`` package (``pip install 'batchik[xacro]'``), the
one ROS maintains, run without ROS: ``$(find PKG)`` and ``package://PKG/...`` in include filenames
resolve to ``DIR/PKG`` for the first of ``package_dirs`` that has it (or to a given directory
named ``PKG`` itself; ``$(find PKG)`` then asks a sourced ROS 2 workspace, where there is one).
xacro has no hook for package look-ups, so while a file is expanded its ``$(find)`` function and
include-path function are swapped for these (under a lock: xacro keeps its state in module
globals), and restored afterwards.

A xacro file reads other files (``<xacro:include>``, ``xacro.load_yaml``) only from its own folder
(and below), the package folders (``package_dirs``, and a package a sourced ROS workspace finds) and
the folders given as ``allow_paths``; any other path, ``/etc/passwd`` say, is refused in one line
naming it, before it is opened (symbolic links are followed to where they lead first).

Every description's numbers are checked before a URDF parser sees them (:func:`check_urdf_numbers`):
urdfdom, which Pinocchio builds its model with, prints several lines to stderr for a NaN or a vector
of two numbers and then fails without saying where; batchik names the joint or link and the attribute.

Two other descriptions are converted to URDF text, so that everything downstream (the chain, the
Pinocchio oracle) reads one format:

- :func:`chain_to_urdf`: a ``pytorch_kinematics.Chain`` (what that library's users already have);
  the URDF reproduces the chain's own ``forward_kinematics`` for every frame, and is checked
  against it (through Pinocchio) before it is returned.
- :func:`mjcf_to_urdf`: a MuJoCo MJCF file (``.xml`` or ``.mjcf`` whose root is ``<mujoco>``) with
  hinge and slide joints, compiled by MuJoCo itself (``pip install 'batchik[mjcf]'``) so that
  defaults, angle units, every orientation form and includes mean what they mean to MuJoCo.

The URDF text then becomes a robot: the paths of joints from the base to each end frame, their
constant transforms with every axis turned onto local z (:class:`batchik.robots.ChainConstants`),
the variables (mimic followers resolved to their root leader, zero-range joints locked), the
pytorch-kinematics chain, and a Pinocchio model built from the same text (a URDF it cannot read is
refused at load, not at the first solve).
"""

from __future__ import annotations

import contextlib
import copy
import glob as globlib
import io
import logging
import math
import os
import re
import threading
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import TYPE_CHECKING

import numpy as np
import torch

from . import checks
from .errors import (
    BatchikWarning,
    EndFrameWarning,
    FrameNotFoundError,
    InputError,
    InputTypeError,
    RobotError,
    URDFError,
    UnsupportedJointError,
)
from .io import open_regular_file, read_regular_file
from .registry import example_robot_data_dir, robot_spec
from .robots import ChainConstants, Robot, canonical_device, check_dtype, lock_variables

if TYPE_CHECKING:
    import pytorch_kinematics

__all__ = ["DESCRIPTION_SUFFIXES", "MJCF_SUFFIXES", "MAX_DESCRIPTION_BYTES", "captured_stderr", "chain_to_urdf",
           "check_description_file", "check_package_dirs", "check_urdf_numbers", "expand_xacro", "find_package",
           "is_chain", "is_mjcf", "load_robot", "mjcf_to_urdf", "parser_complaint", "read_description",
           "refuse_xacro", "sub_robot"]

MAX_DESCRIPTION_BYTES = 64 << 20
"""Largest description file read (64 MiB; a humanoid's URDF is well under 1 MiB)."""

MJCF_SUFFIXES = (".xml", ".mjcf")
"""Suffixes of an MJCF file (read as MJCF when its root element is ``<mujoco>``)."""

DESCRIPTION_SUFFIXES = (".urdf", ".xacro", *MJCF_SUFFIXES)
"""File suffixes :func:`batchik.load_robot` takes for a description file (``arm.urdf.xacro`` is a xacro)."""

_PACKAGE = "package://"
_XACRO_LOCK = threading.Lock()
_HINT = ("name the file .xacro so that batchik expands it (load_robot(path, package_dirs=[...]), "
         "batchik --package-dir DIR), or expand it first: xacro FILE > robot.urdf")


def check_package_dirs(package_dirs, argument: str = "package_dirs") -> tuple[Path, ...]:
    """``package_dirs`` (None, one directory, or an iterable of them) as a tuple of existing
    directories; :class:`~batchik.errors.InputError` naming the first that is not one (the
    argument called ``argument``)."""
    if package_dirs is None:
        return ()
    if isinstance(package_dirs, (str, os.PathLike)):
        package_dirs = [package_dirs]
    if not isinstance(package_dirs, Iterable):
        raise InputTypeError(f"{argument}: expected a directory or a list of them, got {type(package_dirs).__name__}",
                             argument=argument)
    out = []
    for d in package_dirs:
        if not isinstance(d, (str, os.PathLike)):
            raise InputTypeError(f"{argument}: expected directory paths, got a {type(d).__name__}",
                                 argument=argument)
        p = Path(d).expanduser()
        if not p.is_dir():
            raise InputError(f"{argument}: {str(d)!r} is not a directory", argument=argument)
        out.append(p.resolve())
    return tuple(out)


def find_package(name: str, package_dirs: Iterable[Path]) -> Path:
    """The directory of package ``name``: ``DIR/name`` for the first ``DIR`` of ``package_dirs``
    that has it, or a ``DIR`` that is itself named ``name``."""
    package_dirs = tuple(package_dirs)
    for d in package_dirs:
        if (d / name).is_dir():
            return d / name
        if d.name == name:
            return d
    where = ", ".join(repr(str(d)) for d in package_dirs) or "none given"
    raise URDFError(f"robot: package {name!r} not found in the package directories ({where}); give the folder "
                    "that holds it with package_dirs=[...] (batchik --package-dir DIR)")


def check_description_file(path: str | os.PathLike) -> Path:
    """``path`` if it is a regular, non-empty file of at most :data:`MAX_DESCRIPTION_BYTES`;
    :class:`URDFError` saying what it is otherwise (missing, a directory, a FIFO or device, empty,
    too large). Nothing is read: a FIFO is judged without blocking."""
    path = Path(path)
    if not os.path.lexists(path):
        raise URDFError(f"robot: URDF file {str(path)!r} does not exist", argument="robot")
    f, _ = open_regular_file(path, "robot", what="URDF, xacro or MJCF file",
                             limit=MAX_DESCRIPTION_BYTES, error=URDFError)
    f.close()
    return path


def read_description(path: Path, package_dirs=None, *, allow_paths=None) -> str:
    """The URDF text of the description file ``path``: a ``.xacro`` file expanded (see the module
    docstring; ``allow_paths``: folders besides its own and the packages' it may read), an MJCF
    file converted (:func:`mjcf_to_urdf`), a plain URDF as it is, unless it holds xacro (then
    :class:`URDFError`). ``path`` must be a regular, non-empty file (:func:`check_description_file`),
    and the text's numbers are checked (:func:`check_urdf_numbers`)."""
    path = Path(path)
    dirs = check_package_dirs(package_dirs)
    allowed = check_package_dirs(allow_paths, argument="allow_paths")
    check_description_file(path)
    if path.suffix.lower() == ".xacro":
        xml = expand_xacro(path, dirs, allow_paths=allowed)
        check_urdf_numbers(xml, f"{path} (expanded)", lines=False)
        return xml
    if path.suffix.lower() in MJCF_SUFFIXES and is_mjcf(path):
        return mjcf_to_urdf(path)
    data = read_regular_file(path, "robot", what="URDF, xacro or MJCF file",
                             limit=MAX_DESCRIPTION_BYTES, error=URDFError)
    try:
        xml = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise URDFError(f"robot: cannot read {str(path)!r}: not UTF-8 text ({exc.reason} at byte {exc.start})",
                        argument="robot") from None
    if not xml.strip():
        raise URDFError(f"robot: {str(path)!r} holds only white space, not a URDF", argument="robot")
    refuse_xacro(xml, str(path))
    check_urdf_numbers(xml, str(path))
    return xml


# The numbers urdfdom reads, by element: attribute -> count (None: one number). Elements are found
# where urdfdom looks for them (a <gazebo> or <transmission> block is not read by it).
_JOINT_NUMBERS = {
    "origin": {"xyz": 3, "rpy": 3},
    "axis": {"xyz": 3},
    "limit": {"lower": None, "upper": None, "effort": None, "velocity": None},
    "safety_controller": {"soft_lower_limit": None, "soft_upper_limit": None, "k_position": None,
                          "k_velocity": None},
    "calibration": {"rising": None, "falling": None},
    "dynamics": {"damping": None, "friction": None},
    "mimic": {"multiplier": None, "offset": None},
}
_GEOMETRY_NUMBERS = {
    "sphere": {"radius": None},
    "box": {"size": 3},
    "cylinder": {"radius": None, "length": None},
    "capsule": {"radius": None, "length": None},
    "mesh": {"scale": 3},
}
_INERTIAL_NUMBERS = {
    "origin": {"xyz": 3, "rpy": 3},
    "mass": {"value": None},
    "inertia": {k: None for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")},
}
_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
_COUNTS = {3: "three", 4: "four"}


def check_urdf_numbers(xml: str, source: str, *, lines: bool = True) -> None:
    """:class:`URDFError` naming the joint or link, the element and the attribute of the first
    number of the URDF text ``xml`` that urdfdom (Pinocchio's parser) would choke on: a word, NaN
    or inf, a vector of other than three numbers (``<axis xyz="0 1">``), an axis of length 0.
    A root element other than ``<robot>`` is refused too (yourdfpy's complaint would be a
    ``KeyError``). Text that is not well-formed XML is left to the parser that reports it.
    ``lines``: say the line (of ``source``'s text) where the element is."""
    from lxml import etree

    try:
        root = etree.fromstring(xml.encode())
    except (etree.XMLSyntaxError, ValueError):
        return
    if not isinstance(root.tag, str) or etree.QName(root).localname != "robot":
        raise URDFError(f"urdf: {source}: the root element is <{etree.QName(root).localname}>, not <robot>: not a "
                        "URDF", argument="urdf")

    def check(el, spec: dict, owner: str) -> None:
        for key, count in spec.items():
            value = el.get(key)
            if value is None:
                continue
            where = f"urdf: {owner} of {source}: <{el.tag} {key}={value!r}>"
            if lines and el.sourceline:
                where += f" (line {el.sourceline})"
            words = value.split()
            want = "one finite number" if count is None else f"{_COUNTS[count]} finite numbers"
            if el.tag == "axis":
                want = "three numbers 'x y z', not all zero (e.g. '0 0 1')"
            for w in words:
                try:
                    finite = math.isfinite(float(w))
                except ValueError:
                    finite = True  # not a number at all: said below
                if not finite:
                    raise URDFError(f"{where}: {w!r} is not a finite number; wanted {want}", argument="urdf")
                if not _NUMBER.fullmatch(w):
                    raise URDFError(f"{where}: {w!r} is not a number; wanted {want}", argument="urdf")
            n = 1 if count is None else count
            if len(words) != n:
                raise URDFError(f"{where}: {len(words)} numbers; wanted {want}", argument="urdf")
            if el.tag == "axis" and not any(float(w) for w in words):
                raise URDFError(f"{where}: the zero vector; an axis wants {want}", argument="urdf")

    for joint in root.findall("joint"):
        owner = f"joint {joint.get('name')!r}"
        for tag, spec in _JOINT_NUMBERS.items():
            if tag == "axis" and joint.get("type") in ("fixed", "floating"):
                continue  # urdfdom reads no axis of these (bundled URDFs give fixed joints '0 0 0')
            for el in joint.findall(tag):
                check(el, spec, owner)
    for link in root.findall("link"):
        owner = f"link {link.get('name')!r}"
        for inertial in link.findall("inertial"):
            for tag, spec in _INERTIAL_NUMBERS.items():
                for el in inertial.findall(tag):
                    check(el, spec, owner)
        for part in (*link.findall("visual"), *link.findall("collision")):
            for el in part.findall("origin"):
                check(el, {"xyz": 3, "rpy": 3}, owner)
            for geometry in part.findall("geometry"):
                for tag, spec in _GEOMETRY_NUMBERS.items():
                    for el in geometry.findall(tag):
                        check(el, spec, owner)
            for el in part.findall("material/color"):
                check(el, {"rgba": 4}, owner)
    for el in root.findall("material/color"):
        check(el, {"rgba": 4}, "a material")


_STDERR_LOCK = threading.RLock()  # re-entrant: a capture inside a capture (a robot built while one is)


@contextlib.contextmanager
def captured_stderr(limit: int = 1 << 16):
    """Capture what is written to file descriptor 2 (C++ libraries' own output: urdfdom's
    ``Error:`` lines) while the block runs; yields a list that receives the captured lines (at most
    ``limit`` bytes of them) when the block ends. Python's ``sys.stderr`` is flushed first, so
    that nothing written before is swallowed. The descriptor is the process's: another thread's
    output in that time is captured too (Pinocchio's parse of a URDF takes milliseconds)."""
    import sys
    import tempfile

    lines: list[str] = []
    with _STDERR_LOCK:
        try:
            sys.stderr.flush()
        except (AttributeError, OSError, ValueError):
            pass
        try:
            saved = os.dup(2)
        except OSError:  # no descriptor 2 (a daemon): nothing to capture
            yield lines
            return
        with tempfile.TemporaryFile() as tmp:
            os.dup2(tmp.fileno(), 2)
            try:
                yield lines
            finally:
                try:
                    sys.stderr.flush()
                except (AttributeError, OSError, ValueError):
                    pass
                os.dup2(saved, 2)
                os.close(saved)
                tmp.seek(0)
                lines.extend(tmp.read(limit).decode("utf-8", "replace").splitlines())


def parser_complaint(lines: list[str]) -> str:
    """The first ``Error:`` line of urdfdom's output (captured by :func:`captured_stderr`), as
    ``" (urdfdom: ...)"``, or ``""``."""
    for line in lines:
        text = line.strip()
        if text.startswith("Error:"):
            return f" (urdfdom: {' '.join(text[len('Error:'):].split())})"
    return ""


def refuse_xacro(xml: str, source: str) -> None:
    """:class:`URDFError` naming the first xacro element (or ``${...}`` / ``$(...)`` expression) of
    a plain URDF's text, with its line: URDF parsers skip such elements without a word."""
    from lxml import etree

    try:
        root = etree.fromstring(xml.encode())
    except etree.XMLSyntaxError:
        # Not well-formed, e.g. a xacro: prefix without its xmlns declaration: look at the text
        # (comments removed); any other syntax error is the URDF parser's to report.
        text = re.sub(r"<!--.*?-->", lambda m: "\n" * m.group(0).count("\n"), xml, flags=re.S)
        m = re.search(r"<\s*xacro:([\w.-]+)", text)
        if m:
            line = text.count("\n", 0, m.start()) + 1
            raise URDFError(f"robot: {source} holds xacro: <xacro:{m.group(1)}> on line {line} is not URDF; {_HINT}")
        return
    for el in root.iter():
        if not isinstance(el.tag, str):
            continue  # comments, processing instructions
        q = etree.QName(el)
        if q.namespace and "xacro" in q.namespace:
            raise URDFError(f"robot: {source} holds xacro: <xacro:{q.localname}> on line {el.sourceline} is not URDF; "
                            f"{_HINT}")
        for key, value in el.attrib.items():
            if "${" in value or "$(" in value:
                raise URDFError(f"robot: {source} holds a xacro expression: <{q.localname} {key}={value!r}> on line "
                                f"{el.sourceline} is not URDF; {_HINT}")


def expand_xacro(path: Path, package_dirs: Iterable[Path] = (), *, allow_paths: Iterable[Path] = ()) -> str:
    """The URDF text of the xacro file ``path``, packages found in ``package_dirs``; the files it
    includes or loads must lie in its folder, a package folder or one of ``allow_paths`` (see the
    module docstring)."""
    try:
        import xacro
        from xacro import substitution_args
    except ImportError as exc:
        raise ImportError(f"robot: {str(path)!r} is a xacro file; expanding it needs the xacro package: "
                          "pip install 'batchik[xacro]'") from exc
    path = check_description_file(path).resolve()
    dirs = tuple(package_dirs)
    roots = [path.parent, *(Path(d).resolve() for d in (*dirs, *allow_paths))]
    own_abs, own_find = xacro.abs_filename_spec, substitution_args._eval_find

    def find(pkg: str) -> str:
        try:
            return str(find_package(pkg, dirs))
        except URDFError:
            try:
                found = own_find(pkg)  # a sourced ROS 2 workspace (ament), where there is one
            except Exception:
                pass
            else:
                roots.append(Path(found).resolve())  # a package the workspace provides may be read
                return found
            raise

    def allowed(file: str) -> None:
        real = Path(os.path.realpath(file))
        if not any(real == r or r in real.parents for r in roots):
            raise URDFError(f"robot: xacro file {str(path)!r} reads {os.path.normpath(file)!r}, outside its folder "
                            "and the package folders; to allow it, pass its folder with package_dirs=[...] "
                            "(batchik --package-dir DIR)", argument="robot")

    def include_path(spec: str) -> str:
        if spec.startswith(_PACKAGE):
            pkg, _, rest = spec[len(_PACKAGE):].partition("/")
            out = str(find_package(pkg, dirs) / rest)
        else:
            out = own_abs(spec)
        # Checked before xacro opens anything: an include (a glob: each file it matches) or a
        # load_yaml, both of which ask for their path here.
        for file in (globlib.glob(out) if re.search(r"[*?\[]", out) else [out]):
            allowed(file)
        return out

    with (_XACRO_LOCK, _swapped(substitution_args, "_eval_find", find),
          _swapped(xacro, "abs_filename_spec", include_path)):
        try:
            xacro.init_stacks(str(path))
            doc = xacro.parse(None, str(path))
            xacro.process_doc(doc)
            return doc.toxml()
        except URDFError:
            raise
        except Exception as exc:  # XacroException, expat errors, a failing expression...
            cause = _wrapped_urdf_error(exc)
            if cause is not None:  # a package not found, a path refused: wrapped by xacro
                raise cause from None
            raise URDFError(f"robot: cannot expand xacro file {str(path)!r}: {' '.join(str(exc).split())}") from exc
        finally:
            xacro.all_includes.clear()


def _wrapped_urdf_error(exc: BaseException) -> URDFError | None:
    """The URDFError that xacro wrapped into ``exc`` (its ``exc`` attribute, or the chain of
    causes: an expression's error is wrapped once per enclosing expression), if any."""
    seen = 0
    while exc is not None and seen < 50:
        if isinstance(exc, URDFError):
            return exc
        seen += 1
        exc = getattr(exc, "exc", None) or exc.__cause__ or exc.__context__
    return None


@contextlib.contextmanager
def _swapped(module, name: str, value):
    before = getattr(module, name)
    setattr(module, name, value)
    try:
        yield
    finally:
        setattr(module, name, before)


# --- Converters to URDF text: a pytorch-kinematics Chain, an MJCF file ---------------------------

ROTATION_TOLERANCE = 1e-5
"""Largest entry of ``|R^T R - I|`` (and of ``|last row - [0, 0, 0, 1]|``) of a transform a converter
takes as rigid: pytorch-kinematics computes its offsets in float32 unless told otherwise (~1e-7
off); what is written is the nearest rotation."""

CHAIN_CHECK_TOLERANCE = 1e-5
"""Largest entry of the difference between a chain's ``forward_kinematics`` and the converted
URDF's (Pinocchio, float64) that :func:`chain_to_urdf` accepts [m, and unitless for the rotation
entries]: a check against misreading the chain (off by a link offset), not a precision bound
(a float32 chain agrees to ~1e-6, a float64 one to ~1e-15)."""

_RPY_TOLERANCE = 1e-12


@dataclass(frozen=True)
class _Joint:
    """One URDF joint. ``origin`` ``(4, 4)`` places the joint frame in the parent link's frame; the
    child link's frame is the joint frame turned about (moved along) ``axis`` by ``q``.
    ``velocity = effort = 0`` means unknown (batchik reads no velocity limit)."""

    name: str
    type: str  # fixed, revolute, continuous, prismatic
    parent: str
    child: str
    origin: np.ndarray
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    lower: float = 0.0
    upper: float = 0.0
    velocity: float = 0.0
    effort: float = 0.0


def _unique(name: str, taken: set[str]) -> str:
    """``name``, or ``name_1``, ``name_2``... the first not in ``taken`` (which it joins)."""
    out, i = name, 0
    while out in taken:
        i += 1
        out = f"{name}_{i}"
    taken.add(out)
    return out


def _rpy_matrix(rpy) -> np.ndarray:
    """URDF's ``rpy``: ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``."""
    (cr, cp, cy), (sr, sp, sy) = np.cos(rpy), np.sin(rpy)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def _rpy(R: np.ndarray) -> np.ndarray:
    """``[roll, pitch, yaw]`` of the rotation ``R``, precise at and near gimbal lock: the yaw is
    taken first, then pitch and roll from ``Rz(-yaw) @ R = Ry(pitch) @ Rx(roll)``, whose entries
    used are of order one (at ``pitch = +-pi/2`` any yaw does, and the roll makes up for it)."""
    yaw = math.atan2(R[1, 0], R[0, 0])
    c, s = math.cos(yaw), math.sin(yaw)
    M = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]]) @ R
    return np.array([math.atan2(-M[1, 2], M[1, 1]), math.atan2(-M[2, 0], M[0, 0]), yaw])


def _xyz_rpy(T, what: str) -> tuple[np.ndarray, np.ndarray]:
    """The URDF ``<origin xyz= rpy=>`` of the rigid transform ``T (4, 4)``; :class:`URDFError` for
    one that is not rigid (to :data:`ROTATION_TOLERANCE`)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise URDFError(f"{what}: expected a finite 4x4 transform, got {T.tolist()}")
    R = T[:3, :3]
    off = max(float(np.abs(R.T @ R - np.eye(3)).max()), float(np.abs(T[3] - (0.0, 0.0, 0.0, 1.0)).max()))
    det = float(np.linalg.det(R))
    if off > ROTATION_TOLERANCE or det <= 0:
        raise URDFError(f"{what}: the transform is not rigid (|R^T R - I| or its last row off by {off:.3g}, "
                        f"det R = {det:.6g}); a URDF origin is a rotation and a translation")
    U, _, Vt = np.linalg.svd(R)
    R = U @ Vt  # the nearest rotation (R itself, to rounding, for a float64 one)
    rpy = _rpy(R)
    err = float(np.abs(_rpy_matrix(rpy) - R).max())
    if err > _RPY_TOLERANCE:  # cannot happen: the check that says so
        raise URDFError(f"{what}: the rpy {rpy.tolist()} found reproduces the rotation only to {err:.3g}")
    return T[:3, 3].copy(), rpy


def _floats(values) -> str:
    return " ".join(repr(float(v) + 0.0) for v in values)  # the shortest text that reads back the same; no -0.0


def _write_urdf(name: str, links: list[str], joints: list[_Joint]) -> str:
    from lxml import etree

    try:
        robot = etree.Element("robot", name=name)
        for link in links:
            etree.SubElement(robot, "link", name=link)
        for j in joints:
            el = etree.SubElement(robot, "joint", name=j.name, type=j.type)
            etree.SubElement(el, "parent", link=j.parent)
            etree.SubElement(el, "child", link=j.child)
            xyz, rpy = _xyz_rpy(j.origin, f"joint {j.name!r}")
            etree.SubElement(el, "origin", xyz=_floats(xyz), rpy=_floats(rpy))
            if j.type != "fixed":
                etree.SubElement(el, "axis", xyz=_floats(j.axis))
            # URDF parsers (urdfdom, Pinocchio's) want effort and velocity in every <limit>
            if j.type in ("revolute", "prismatic"):
                etree.SubElement(el, "limit", lower=repr(float(j.lower)), upper=repr(float(j.upper)),
                                 effort=repr(float(j.effort)), velocity=repr(float(j.velocity)))
            elif j.type == "continuous" and (j.velocity or j.effort):
                etree.SubElement(el, "limit", effort=repr(float(j.effort)), velocity=repr(float(j.velocity)))
    except ValueError as exc:  # a name that XML cannot hold (a control character...)
        raise URDFError(f"robot: cannot write the URDF of {name!r}: {exc}") from exc
    return '<?xml version="1.0"?>\n' + etree.tostring(robot, pretty_print=True, encoding="unicode")


def _unit_axis(axis, what: str) -> tuple[float, float, float]:
    a = np.asarray(axis, dtype=np.float64).reshape(-1)
    n = float(np.linalg.norm(a)) if a.shape == (3,) else math.nan
    if not math.isfinite(n) or n < 1e-9:
        raise URDFError(f"{what}: has a zero or invalid axis {a.tolist()}")
    return tuple(float(x) for x in a / n)


# --- pytorch-kinematics Chain -------------------------------------------------------------------

def is_chain(obj) -> bool:
    """True for a ``pytorch_kinematics.Chain`` (a ``SerialChain`` is one)."""
    if isinstance(obj, (str, os.PathLike)):
        return False
    try:
        from pytorch_kinematics.chain import Chain
    except ImportError:
        return False
    return isinstance(obj, Chain)


def chain_to_urdf(chain, name: str = "robot") -> str:
    """The URDF text of the ``pytorch_kinematics.Chain`` ``chain``, whose links are the chain's
    frames (by name) and whose joints are theirs: ``forward_kinematics`` of the chain and
    Pinocchio's of the URDF agree for every frame.

    pytorch-kinematics places a frame in its parent's as ``link.offset @ joint.offset @ motion(q)``
    (both offsets optional); the joint's origin is the two offsets composed, its axis the chain's.
    A root frame that is not at the chain's origin (an offset, or a joint of its own) hangs below an
    added root link ``world`` (``world_1``... when a frame has that name), so that poses in the
    URDF's root link are the chain's. Fixed joints without a name (or with a taken one) are named
    ``CHILD_fixed``. A ``SerialChain`` holds only its own frames, root to end: that is what it
    converts to.

    Limits: a revolute joint without limits (``None`` or infinite) becomes ``continuous``; a
    prismatic joint must have finite ones (URDF and batchik want them). A revolute joint with
    limits ``(0, 0)`` is what pytorch-kinematics makes of a URDF ``continuous`` joint that has a
    ``<limit effort= velocity=>`` tag: it is written as it is (zero range, which
    :func:`batchik.load_robot` locks) with a :class:`~batchik.errors.BatchikWarning`: load such a
    URDF from its file. Velocity and effort limits are kept where the chain has them. Visuals and
    inertias are not converted.

    The result is checked against the chain's own ``forward_kinematics`` at random configurations
    (a float64 copy; to :data:`CHAIN_CHECK_TOLERANCE`), so that a pytorch-kinematics version that
    composes offsets otherwise gives an error, not a wrong robot.

    Raises:
        InputTypeError: ``chain`` is not a Chain, or ``name`` not a non-empty str.
        URDFError: duplicate frame or joint names, a movable joint without a name, an offset that
            is not rigid (or a batch of them), a zero axis, bad limits, or the check failing.
    """
    if not is_chain(chain):
        raise InputTypeError(f"chain: expected a pytorch_kinematics Chain, got {type(chain).__name__}",
                             argument="chain")
    if not isinstance(name, str) or not name:
        raise InputTypeError(f"name: expected a non-empty str, got {name!r}", argument="name")
    pairs = []  # (frame, its name, its parent's name or None), parents first
    stack = [(chain._root, None)]  # pytorch-kinematics has no public accessor for the root frame
    while stack:
        frame, parent = stack.pop()
        fname = str(frame.name).strip("\n")  # the names forward_kinematics returns
        pairs.append((frame, fname, parent))
        stack.extend((c, fname) for c in reversed(frame.children))
    names = [n for _, n, _ in pairs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise URDFError(f"chain: frame names {dup} appear more than once; URDF link names must be unique")
    movable = [f.joint.name for f, _, _ in pairs if f.joint.joint_type != "fixed"]
    if any(not isinstance(n, str) or not n for n in movable):
        raise URDFError(f"chain: a movable joint has no name (joint names {movable})")
    dup = sorted({n for n in movable if movable.count(n) > 1})
    if dup:
        raise URDFError(f"chain: movable joint names {dup} appear more than once")
    taken_links, taken_joints = set(names), set(movable)
    links, joints = list(names), []
    for frame, fname, parent in pairs:
        origin = (_offset(frame.link.offset, f"chain: link offset of frame {fname!r}")
                  @ _offset(frame.joint.offset, f"chain: joint offset of frame {fname!r}"))
        if parent is None:
            if frame.joint.joint_type == "fixed" and np.array_equal(origin, np.eye(4)):
                continue
            parent = _unique("world", taken_links)
            links.insert(0, parent)
        joints.append(_chain_joint(frame, fname, parent, origin, taken_joints))
    xml = _write_urdf(name, links, joints)
    _check_chain(chain, xml, names)
    return xml


def _offset(t, what: str) -> np.ndarray:
    """A pytorch-kinematics ``Transform3d`` (or ``None``) as one float64 ``(4, 4)`` matrix."""
    if t is None:
        return np.eye(4)
    import torch

    m = t.get_matrix().detach().to(device="cpu", dtype=torch.float64).numpy()
    if m.shape != (1, 4, 4):
        raise URDFError(f"{what}: a batch of {m.shape[0]} transforms; a chain's offset is one")
    return m[0]


def _limit_pair(value, what: str) -> tuple[float | None, float | None]:
    if value is None:
        return None, None
    try:
        lo, hi = value
        return (None if lo is None else float(lo)), (None if hi is None else float(hi))
    except (TypeError, ValueError) as exc:
        raise URDFError(f"{what}: expected (lower, upper), got {value!r}") from exc


def _chain_joint(frame, child: str, parent: str, origin: np.ndarray, taken: set[str]) -> _Joint:
    j = frame.joint
    if j.joint_type == "fixed":
        own = j.name if isinstance(j.name, str) and j.name and j.name not in taken else f"{child}_fixed"
        return _Joint(_unique(own, taken), "fixed", parent, child, origin)
    what = f"chain: joint {j.name!r}"
    if j.joint_type not in ("revolute", "prismatic"):
        raise UnsupportedJointError(f"{what} is of type {j.joint_type!r}; supported: fixed, revolute, prismatic")
    axis = _unit_axis(j.axis.detach().cpu().double().numpy() if hasattr(j.axis, "detach") else j.axis, what)
    lo, hi = _limit_pair(j.limits, f"{what} limits")
    speed = [abs(v) for v in _limit_pair(j.velocity_limits, f"{what} velocity_limits") if v is not None]
    force = [abs(v) for v in _limit_pair(j.effort_limits, f"{what} effort_limits") if v is not None]
    velocity = max(speed) if speed and math.isfinite(max(speed)) else 0.0
    effort = max(force) if force and math.isfinite(max(force)) else 0.0
    kind = j.joint_type
    if kind == "revolute" and (lo is None or hi is None or (lo == -math.inf and hi == math.inf)):
        return _Joint(j.name, "continuous", parent, child, origin, axis, velocity=velocity, effort=effort)
    if lo is None or hi is None or not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
        raise URDFError(f"{what} ({kind}) has limits ({lo}, {hi}); wanted finite lower <= upper"
                        + (" (a URDF prismatic joint has limits)" if kind == "prismatic" else ""))
    if kind == "revolute" and lo == hi == 0.0:
        warnings.warn(f"{what} has limits (0, 0), which is what pytorch-kinematics makes of a URDF continuous "
                      "joint with a <limit> tag: it is taken as a zero-range joint (locked); load the URDF file "
                      "itself to keep it continuous", BatchikWarning, stacklevel=3)
    return _Joint(j.name, kind, parent, child, origin, axis, lo, hi, velocity, effort)


def _check_chain(chain, xml: str, frames: list[str]) -> None:
    """:class:`URDFError` unless Pinocchio's FK of the URDF ``xml`` equals ``chain``'s own
    ``forward_kinematics`` (in float64) for every frame, at a few random configurations."""
    import pinocchio as pin
    import torch
    from pytorch_kinematics.chain import Chain

    c64 = copy.deepcopy(chain).to(dtype=torch.float64, device="cpu")  # to() changes a chain in place
    names = c64.get_joint_parameter_names()
    lo, hi = (np.asarray(v, dtype=np.float64) for v in c64.get_joint_limits())
    u = np.random.default_rng(0).uniform(size=(3, len(names)))
    bounded = np.isfinite(lo) & np.isfinite(hi)
    th = np.where(bounded, np.nan_to_num(lo) + u * np.nan_to_num(hi - lo), (2 * u - 1) * math.pi)
    poses = Chain.forward_kinematics(c64, torch.tensor(th))  # every frame (SerialChain's own takes end_only)
    model = pin.buildModelFromXML(xml)
    data = model.createData()
    worst, where = 0.0, None
    for b in range(th.shape[0]):
        q = pin.neutral(model)
        for k, n in enumerate(names):
            jm = model.joints[model.getJointId(n)]
            if jm.nq == 2:  # continuous: (cos, sin)
                q[jm.idx_q:jm.idx_q + 2] = math.cos(th[b, k]), math.sin(th[b, k])
            else:
                q[jm.idx_q] = th[b, k]
        pin.framesForwardKinematics(model, data, q)
        for f in frames:
            mine = data.oMf[model.getFrameId(f, pin.BODY)].homogeneous
            err = float(np.abs(mine - poses[f].get_matrix()[b].numpy()).max())
            if err > worst:
                worst, where = err, f
    if worst > CHAIN_CHECK_TOLERANCE:
        from importlib.metadata import version

        raise URDFError(f"chain: the URDF written puts frame {where!r} {worst:.3g} away from the chain's "
                        f"forward_kinematics; this pytorch-kinematics ({version('pytorch-kinematics')}) composes "
                        "frame offsets otherwise than batchik reads them (link.offset @ joint.offset @ motion)")


# --- MJCF -----------------------------------------------------------------------------------------

def is_mjcf(path) -> bool:
    """True when the root element of the file ``path`` is ``<mujoco>`` (read only up to it)."""
    from lxml import etree

    try:
        for _, el in etree.iterparse(str(path), events=("start",)):
            return etree.QName(el).localname == "mujoco"
    except (OSError, etree.XMLSyntaxError):
        return False
    return False


def _compile_mjcf(path: Path):
    try:
        import mujoco
    except ImportError as exc:
        raise ImportError(f"robot: {str(path)!r} is an MJCF file; reading it needs the mujoco package: "
                          "pip install 'batchik[mjcf]'") from exc
    check_description_file(path)
    try:
        if path.suffix.lower() == ".xml":
            spec = mujoco.MjSpec.from_file(str(path))
        else:  # MuJoCo reads files by their suffix and knows no .mjcf: the text, assets beside it
            spec = mujoco.MjSpec.from_string(path.read_text())
            spec.modelfiledir = str(path.resolve().parent)
        # MuJoCo's compiler refuses a moving body without mass or inertia (a file that describes
        # kinematics only); neither matters here, so both get a floor far below any real one.
        spec.compiler.boundmass = max(spec.compiler.boundmass, 1e-9)
        spec.compiler.boundinertia = max(spec.compiler.boundinertia, 1e-12)
        return spec.compile()
    except Exception as exc:  # ValueError (XML, compiler), mujoco.FatalError
        raise URDFError(f"mjcf: MuJoCo cannot read {str(path)!r}: {' '.join(str(exc).split())}") from exc


def _quat_pose(pos, quat) -> np.ndarray:
    """``(4, 4)`` of a position and a MuJoCo quaternion ``[w, x, y, z]`` (normalised)."""
    w, x, y, z = np.asarray(quat, dtype=np.float64) / np.linalg.norm(quat)
    T = np.eye(4)
    T[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    T[:3, 3] = pos
    return T


def _translation(p) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = p
    return T


def mjcf_to_urdf(path: str | os.PathLike) -> str:
    """The URDF text of the MJCF file ``path`` (hinge and slide joints), compiled by MuJoCo (the
    ``mujoco`` package: ``pip install 'batchik[mjcf]'``) so that ``<default>`` classes, the
    ``<compiler angle=>`` unit (degrees unless it says radians), every orientation form (``quat``,
    ``euler`` with ``eulerseq``, ``axisangle``, ``xyaxes``, ``zaxis``), ``<frame>``, ``<include>``
    and ``limited="auto"`` mean what they mean to MuJoCo (MuJoCo opens only ``.xml`` files by
    name: a ``.mjcf`` file is given to it as text, its meshes found beside it, but an
    ``<include>`` in it resolves against the working directory: name such a file ``.xml``).

    - Each body is a link of its name (an unnamed one ``body<i>``), the world ``world``; the links
      of the URDF sit where MuJoCo puts the bodies (its ``xpos``, ``xquat``) at every ``qpos``.
    - A body without joints hangs from its parent by a fixed joint ``BODY_fixed``.
    - A hinge or slide joint keeps its name (an unnamed one ``joint<i>``), axis and ``range``
      (radians or metres); a hinge without limits is ``continuous``; a slide needs a range.
      A hinge's ``pos`` (the axis off the body's origin) is written as the joint at that point and
      a fixed joint back to the body's origin, through a link ``BODY_JOINT``; several joints in
      one body are chained the same way, in MuJoCo's order.
    - A named site is a link of its name (``SITE_site`` where a body has that name), fixed to its
      body: the end frames MJCF files usually mark with sites.
    - The free joint of the root body, the one body in ``<worldbody>``, is dropped: that body is
      the URDF's root and poses are in its frame (its pose in the world is a floating base's:
      ``floating_base=True``, CONVENTIONS.md's ``base_pose``). Its sites on the world are dropped
      with the world.
    - Geometry, inertia, actuators, tendons and equality constraints are not converted.

    Raises:
        ImportError: ``mujoco`` is not installed.
        URDFError: MuJoCo cannot compile the file (its message: a nested free joint, a bad
            attribute...), or a slide joint without a range.
        UnsupportedJointError: a ball joint, a free joint elsewhere than on the only top body, or
            a joint with a non-zero ``ref`` (batchik's ``q`` would not be MuJoCo's ``qpos``).
    """
    path = Path(path)
    m = _compile_mjcf(path)  # first: an ImportError that says which extra to install
    import mujoco

    src = str(path)
    kinds = {mujoco.mjtJoint.mjJNT_HINGE: "hinge", mujoco.mjtJoint.mjJNT_SLIDE: "slide",
             mujoco.mjtJoint.mjJNT_BALL: "ball", mujoco.mjtJoint.mjJNT_FREE: "free"}
    parent = [int(p) for p in m.body_parentid]
    links = {m.body(i).name for i in range(m.nbody) if m.body(i).name}
    body = [m.body(i).name or _unique(f"body{i}", links) for i in range(m.nbody)]
    taken = {m.joint(j).name for j in range(m.njnt) if m.joint(j).name}
    joint = [m.joint(j).name or _unique(f"joint{j}", taken) for j in range(m.njnt)]
    top = [b for b in range(1, m.nbody) if parent[b] == 0]
    root = 0
    for j in range(m.njnt):
        b, kind = int(m.jnt_bodyid[j]), kinds.get(int(m.jnt_type[j]), f"type {int(m.jnt_type[j])}")
        where = f"mjcf: joint {joint[j]!r} of body {body[b]!r} of {src}"
        if kind == "free":
            if parent[b] == 0 and len(top) == 1:
                root = b
                continue
            raise UnsupportedJointError(
                f"{where} is a free joint: batchik takes only the root body's, the one body in <worldbody> "
                f"(there are {len(top)}: {', '.join(body[t] for t in top)}), and makes it the base")
        if kind not in ("hinge", "slide"):
            raise UnsupportedJointError(f"{where} is a {kind} joint; supported: hinge, slide (and the root body's "
                                        "free joint, dropped)")
        ref = float(m.qpos0[m.jnt_qposadr[j]])
        if ref != 0.0:
            raise UnsupportedJointError(f"{where} has ref={ref}: a URDF joint has no reference value, so batchik's "
                                        "q would not be MuJoCo's qpos; move the reference into the body's pose")
    sites = {}
    for s in range(m.nsite):
        if m.site(s).name:
            sites[s] = _unique(m.site(s).name if m.site(s).name not in links else f"{m.site(s).name}_site", links)
    out_links, out_joints, inside = [body[root]], [], {root}
    for b in range(root + 1, m.nbody):  # MuJoCo numbers bodies depth first, parents first
        if parent[b] not in inside:
            continue
        inside.add(b)
        T, prev = _quat_pose(m.body_pos[b], m.body_quat[b]), body[parent[b]]
        first, count = int(m.body_jntadr[b]), int(m.body_jntnum[b])
        for j in range(first, first + count):
            hinge = int(m.jnt_type[j]) == mujoco.mjtJoint.mjJNT_HINGE
            pos = np.array(m.jnt_pos[j], dtype=np.float64) if hinge else np.zeros(3)  # a slide's pos moves nothing
            T = T @ _translation(pos)
            child = body[b] if j == first + count - 1 and not pos.any() else _unique(f"{body[b]}_{joint[j]}", links)
            what = f"mjcf: joint {joint[j]!r} of body {body[b]!r} of {src}"
            axis = _unit_axis(m.jnt_axis[j], what)
            lo, hi = (float(x) for x in m.jnt_range[j])
            if not m.jnt_limited[j]:
                if not hinge:
                    raise URDFError(f"{what} is a slide joint without a range; give it one (range=\"lower upper\" "
                                    "[m]): batchik needs finite limits for a prismatic joint")
                out_joints.append(_Joint(joint[j], "continuous", prev, child, T, axis))
            else:
                out_joints.append(_Joint(joint[j], "revolute" if hinge else "prismatic", prev, child, T, axis, lo, hi))
            if child != body[b]:
                out_links.append(child)
            prev, T = child, _translation(-pos)
        if prev != body[b]:  # no joint, or the last one off the body's origin
            out_joints.append(_Joint(_unique(f"{body[b]}_fixed", taken), "fixed", prev, body[b], T))
        out_links.append(body[b])
    for s, name in sites.items():
        b = int(m.site_bodyid[s])
        if b in inside:
            out_links.append(name)
            out_joints.append(_Joint(_unique(f"{name}_fixed", taken), "fixed", body[b], name,
                                     _quat_pose(m.site_pos[s], m.site_quat[s])))
    return _write_urdf(path.stem, out_links, out_joints)


# --- A URDF read into a Robot ------------------------------------------------------------------

_SUPPORTED = ("revolute", "continuous", "prismatic", "fixed")


def _read_urdf(xml: str, source: str):
    import yourdfpy
    from lxml import etree

    try:
        etree.fromstring(xml.encode())
    except etree.XMLSyntaxError as exc:  # truncated, empty, not XML: say so before yourdfpy retries
        raise URDFError(f"urdf: cannot parse {source}: not well-formed XML ({exc})") from exc
    quiet = logging.getLogger("yourdfpy")  # it logs lxml's complaint, then retries: our error says it
    level = quiet.level
    quiet.setLevel(logging.CRITICAL + 1)
    try:
        urdf = yourdfpy.URDF.load(
            io.BytesIO(xml.encode()),
            build_scene_graph=False,
            load_meshes=False,
            build_collision_scene_graph=False,
            load_collision_meshes=False,
        )
    except Exception as exc:  # lxml, KeyError, ValueError...: all mean the file is not a usable URDF
        raise URDFError(f"urdf: cannot parse {source}: {type(exc).__name__}: {exc}") from exc
    finally:
        quiet.setLevel(level)
    if urdf.robot is None or not urdf.robot.links:
        raise URDFError(f"urdf: {source} has no <link>")
    return urdf


def _chain_path(urdf, base: str, ee: str, source: str) -> list:
    robot = urdf.robot
    for kind, names in (("link", [lk.name for lk in robot.links]), ("joint", [j.name for j in robot.joints])):
        dup = sorted({x for x in names if names.count(x) > 1})
        if dup:
            raise URDFError(f"urdf: {source} has duplicate {kind} names {dup}")
    links = {link.name for link in robot.links}
    parent_joint: dict[str, object] = {}
    for j in robot.joints:
        for end in (j.parent, j.child):
            if end not in links:
                raise URDFError(f"urdf: joint {j.name!r} of {source} names a missing link {end!r}")
        if j.child in parent_joint:
            raise URDFError(
                f"urdf: link {j.child!r} of {source} has two parent joints "
                f"({parent_joint[j.child].name!r}, {j.name!r}): closed kinematic loops are not supported"
            )
        parent_joint[j.child] = j
    if ee not in links:
        raise FrameNotFoundError("ee", ee, links)
    if base not in links:
        raise FrameNotFoundError("base", base, links)
    path = []
    link = ee
    seen = set()
    while link != base:
        if link in seen:
            raise URDFError(f"urdf: {source} has a cycle through link {link!r}")
        seen.add(link)
        j = parent_joint.get(link)
        if j is None:
            raise URDFError(f"base: link {base!r} is not an ancestor of ee {ee!r} in {source}")
        path.append(j)
        link = j.parent
    return path[::-1]


def _rotation_z_to(axis: np.ndarray) -> np.ndarray:
    """A rotation ``A`` with ``A @ [0, 0, 1] = axis`` (unit)."""
    z = np.array([0.0, 0.0, 1.0])
    c = float(axis @ z)
    if c > 1 - 1e-12:
        return np.eye(3)
    if c < -1 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])
    v = np.cross(z, axis)
    s = np.linalg.norm(v)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]]) / s
    ang = math.atan2(s, c)
    return np.eye(3) + math.sin(ang) * K + (1 - math.cos(ang)) * K @ K


def _homog(R: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    return T


def _shown(frames: tuple[str, ...]) -> str:
    return repr(frames[0]) if len(frames) == 1 else str(list(frames))


def _build_pk_chain(paths: list[list], base: str, frames: tuple[str, ...], axes: dict[str, np.ndarray]):
    """The pytorch-kinematics chain of the paths: a ``SerialChain`` for one frame, else the tree
    ``Chain`` of every link on the paths."""
    import pytorch_kinematics as pk
    from pytorch_kinematics.transforms import Transform3d

    root = pk.Frame(base, link=pk.Link(base), joint=pk.Joint())
    made = {base: root}
    for path in paths:
        parent = root
        for j in path:
            if j.child in made:
                parent = made[j.child]
                continue
            parent = made[j.child] = _pk_frame(pk, Transform3d, j, axes, parent)
    chain = pk.Chain(root, dtype=torch.float64)
    return pk.SerialChain(chain, frames[0], dtype=torch.float64) if len(frames) == 1 else chain


def _pk_frame(pk, Transform3d, j, axes: dict[str, np.ndarray], parent):
    """A pk ``Frame`` for URDF joint ``j`` under ``parent``."""
    origin = np.eye(4) if j.origin is None else np.asarray(j.origin, dtype=np.float64)
    kind = {"continuous": "revolute"}.get(j.type, j.type)
    axis = axes[j.name] if kind != "fixed" else (0.0, 0.0, 1.0)
    limits = None if j.limit is None or j.type == "continuous" else (j.limit.lower, j.limit.upper)
    joint = pk.Joint(
        j.name,
        offset=Transform3d(matrix=torch.tensor(origin, dtype=torch.float64), dtype=torch.float64),
        joint_type=kind,
        axis=torch.tensor(axis, dtype=torch.float64),
        dtype=torch.float64,
        limits=limits,
    )
    frame = pk.Frame(j.child, link=pk.Link(j.child), joint=joint)
    parent.children = [*parent.children, frame]
    return frame


def load_robot(
    robot: str | Path | pytorch_kinematics.Chain,
    ee: str | Sequence[str] | None = None,
    base: str | None = None,
    *,
    floating_base: bool | None = None,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str = "cpu",
    locked: Mapping[str, float] | None = None,
    package_dirs: str | Path | list[str | Path] | None = None,
) -> Robot:
    """Load a bundled robot by name (``batchik robots`` lists them), any URDF, xacro or MJCF file,
    or a pytorch-kinematics chain.

    Args:
        robot: a bundled name (``"panda"``, ``"ur5"``...), the path of a ``.urdf`` file, a
            ``.xacro`` file (expanded) or an MJCF ``.xml`` / ``.mjcf`` file (converted: hinge and
            slide joints, named after the file), or a ``pytorch_kinematics.Chain`` (a
            ``SerialChain``: its own frames), named ``"chain"`` (see :mod:`batchik.loading`).
        ee: end frame (link name); a bundled robot's default, or the URDF's last link of the
            longest chain when not given for a plain URDF (an :class:`EndFrameWarning` lists the
            other leaf links that joints move and the links named as tool frames, ``*tool*``,
            ``*tcp*``, ``*ee*``, ``*end_effector*``..., when there are any: pass ``ee`` to choose).
            A list of link names makes a robot of several end frames of the tree (``robot.frames``,
            in that order): the variables are the movable joints on every path base -> frame, a
            shared trunk once, in order of first appearance; FK, Jacobians, targets and errors gain
            an ``F`` dimension (also for a list of one).
        base: root link of the chain; the bundled default or the URDF's root link.
        floating_base: the root link floats in the world: six more variables (its pose, see
            ``Robot.solver_robot``), targets and poses in the world frame, results with
            ``base_pose``. Needs ``base`` to be the root link. Default: the bundled robot's
            setting (``talos``, ``g1``), else False.
        dtype: ``torch.float32`` or ``torch.float64`` for the robot's tensors.
        device: where they live (``"cpu"``, ``"cuda"``, ``"cuda:1"``...).
        locked: ``{joint name: value [rad or m]}`` variables to hold fixed (see
            :meth:`Robot.lock`); joints of zero range (``lower == upper``) are locked anyway.
        package_dirs: folders holding the packages a xacro file names (``$(find PKG)``,
            ``package://PKG/...`` includes): ``PKG`` is looked up as ``DIR/PKG``.

    Raises:
        UnknownRobotError: neither a bundled name nor an existing file (close names are listed).
        FrameNotFoundError: ``ee`` or ``base`` is not a link (close names are listed).
        URDFError: the file is malformed, holds xacro without being a ``.xacro`` file, ``base`` is
            not an ancestor of ``ee``, a mimic leader's limits and its followers' have no value in
            common, or every joint has zero range.
        UnsupportedJointError: the chain holds a floating or planar joint (or a mimic of one).
        InputError, InputTypeError: a bad ``locked`` (see :meth:`Robot.lock`).
    """
    check_dtype(dtype)
    chain = is_chain(robot)
    if not chain:
        robot = checks.check_robot_name("robot", robot)
    device = canonical_device(device)
    frame_list = None
    if ee is not None and not isinstance(ee, str):
        if not isinstance(ee, (list, tuple)) or not ee:
            raise InputTypeError(f"ee: expected a link name or a non-empty list of them, got {checks.show_value(ee)}",
                                 argument="ee")
        frame_list = tuple(ee)
        dup = sorted({f for f in frame_list if frame_list.count(f) > 1})
        if dup:
            raise InputError(f"ee: frames listed twice: {dup}", argument="ee")
    for arg, value in (("base", base), *(("ee", f) for f in (frame_list or (ee,)))):
        if value is not None and (not isinstance(value, str) or not value):
            raise InputTypeError(f"{arg}: expected a link name (non-empty str), got {value!r}", argument=arg)
    if floating_base is not None:
        floating_base = checks.check_bool("floating_base", floating_base)
    path = None if chain else Path(robot)
    if chain:  # a pytorch-kinematics Chain: no file, the URDF text it converts to
        name, urdf_path = "chain", None
        default_ee, default_base, default_floating = None, None, False
    elif path.suffix.lower() in DESCRIPTION_SUFFIXES or path.is_file():
        check_description_file(path)  # missing, a directory, a FIFO, empty: said as it is
        name, urdf_path = path.stem, path.resolve()
        default_ee, default_base, default_floating = None, None, False
    else:
        spec = robot_spec(str(robot))
        name, urdf_path = spec.name, example_robot_data_dir() / spec.urdf
        default_ee, default_base, default_floating = spec.ee, spec.base, spec.floating
    xml = chain_to_urdf(robot, "chain") if chain else read_description(urdf_path, package_dirs)
    source = "the chain" if chain else str(urdf_path)
    urdf = _read_urdf(xml, source)
    root = _root_link(urdf, source)
    floating = default_floating if floating_base is None else floating_base
    base = base or default_base or root
    if floating and base != root:
        raise InputError(
            f"base: a floating base is the URDF's root link {root!r}, got base={base!r}", argument="base"
        )
    if frame_list is None:
        if ee is None and isinstance(default_ee, tuple):
            frame_list = default_ee
        else:
            frame_list = (ee or default_ee or _deepest_link(urdf),)
    frame_dim = not isinstance(ee, str) and (ee is not None or isinstance(default_ee, tuple))
    paths = [_chain_path(urdf, base, f, source) for f in frame_list]
    robot = _robot_from_paths(name, urdf_path, xml, base, frame_list, paths, dtype, device, urdf,
                              frame_dim=frame_dim, floating=floating)
    return robot if locked is None else robot.lock(locked)


def _root_link(urdf, source: str) -> str:
    children = {j.child for j in urdf.robot.joints}
    roots = [link.name for link in urdf.robot.links if link.name not in children]
    if len(roots) != 1:
        raise URDFError(f"urdf: {source} must have exactly one root link, found {roots}")
    return roots[0]


def _deepest_link(urdf) -> str:
    children: dict[str, list[str]] = {}
    for j in urdf.robot.joints:
        children.setdefault(j.parent, []).append(j.child)

    def depth(link: str) -> tuple[int, str]:
        kids = children.get(link, [])
        if not kids:
            return 0, link
        d, leaf = max(depth(k) for k in kids)
        return d + 1, leaf

    leaf = depth(_root_link(urdf, "the URDF"))[1]
    # Leaves that movable joints drive are the candidate end frames: several means a guess.
    parent = {j.child: j for j in urdf.robot.joints}

    def driven(link: str) -> bool:
        while link in parent:
            if parent[link].type != "fixed":
                return True
            link = parent[link].parent
        return False

    leaves = sorted(lk.name for lk in urdf.robot.links if lk.name not in children and driven(lk.name))
    # A tool frame is often not a leaf (TIAGo Pro's arm_right_tool_link carries the gripper): links
    # named as one are candidates too (listed apart from the leaves).
    tools = sorted(lk.name for lk in urdf.robot.links
                   if lk.name in children and driven(lk.name) and _names_tool_frame(lk.name))
    if len(leaves) + len(tools) > 1:
        def show(names):
            return ", ".join(names[:12]) + (f" and {len(names) - 12} more" if len(names) > 12 else "")

        which = (f"the deepest of the {len(leaves)} leaf links that joints move ({show(leaves)})" if len(leaves) > 1
                 else "the only leaf link that joints move")
        named = f"; links named as tool frames: {show(tools)}" if tools else ""
        warnings.warn(f"ee: not given; took {leaf!r}, {which}{named}; pass ee= (--ee) to choose",
                      EndFrameWarning, stacklevel=3)
    return leaf


_TOOL_WORDS = frozenset({"tool", "tcp", "ee", "eef", "end", "effector", "endeffector", "flange"})
"""Words of a link name (split at ``_``, ``-``, ``.``, digits and camelCase) that name a tool frame."""


def _names_tool_frame(name: str) -> bool:
    """Whether a link's name says it is a tool frame: ``arm_tool_link``, ``tool0``, ``panda_hand_tcp``,
    ``link_eef``, ``ee_link``, ``j2s6s200_end_effector``, ``EndEffector`` (not ``gripper_finger``)."""
    words = re.split(r"[^a-z]+", re.sub(r"([a-z])([A-Z])", r"\1_\2", name).lower())
    return not _TOOL_WORDS.isdisjoint(words)


def _root_leader(urdf, j, source: str) -> tuple[object, float, float]:
    """The joint that ``j`` (a mimic follower) finally follows, and the composed ``multiplier``
    and ``offset``: ``q_j = multiplier * q_leader + offset``."""
    joints = {x.name: x for x in urdf.robot.joints}
    mult, off, seen, cur = 1.0, 0.0, [j.name], j
    while cur.mimic is not None:
        m = 1.0 if cur.mimic.multiplier is None else float(cur.mimic.multiplier)
        o = 0.0 if cur.mimic.offset is None else float(cur.mimic.offset)
        if not (math.isfinite(m) and math.isfinite(o)) or m == 0.0:
            raise URDFError(f"urdf: joint {cur.name!r} of {source} has <mimic multiplier={m} offset={o}>; "
                            "wanted finite values and a non-zero multiplier")
        mult, off = mult * m, mult * o + off  # q_cur = m q_next + o, composed into q_j
        nxt = joints.get(cur.mimic.joint)
        if nxt is None:
            raise URDFError(f"urdf: joint {cur.name!r} of {source} mimics {cur.mimic.joint!r}, which is not a joint")
        if nxt.name in seen:
            raise URDFError(f"urdf: the mimic joints {seen} of {source} follow each other in a cycle")
        seen.append(nxt.name)
        cur = nxt
    if cur.type not in ("revolute", "continuous", "prismatic"):
        raise UnsupportedJointError(f"urdf: joint {j.name!r} mimics {cur.name!r} of type {cur.type!r}; "
                                    "a leader must be revolute, continuous or prismatic")
    return cur, mult, off


def _own_limits(j) -> tuple[float, float, float]:
    """``lower, upper, velocity`` of one movable URDF joint (continuous: infinite limits)."""
    if j.type == "continuous":
        lo, hi = -math.inf, math.inf
    else:
        if j.limit is None or j.limit.lower is None or j.limit.upper is None:
            raise URDFError(f"urdf: {j.type} joint {j.name!r} has no <limit lower= upper=>")
        lo, hi = float(j.limit.lower), float(j.limit.upper)
        if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
            raise URDFError(f"urdf: joint {j.name!r} has limits [{lo}, {hi}]; wanted finite lower <= upper")
    v = j.limit.velocity if j.limit is not None and j.limit.velocity else math.inf
    return lo, hi, float(v)


def _tree_joints(base: str, frames: tuple[str, ...], paths: list[list]):
    """The movable joints of the paths base -> frame, each once in order of first appearance, with
    the constant transforms of :class:`ChainConstants`: ``(joints, axes, parents, offsets,
    frame_parents, frame_offsets)``."""
    index: dict[str, int] = {}
    joints, axes, parents, offsets = [], [], [], []
    frame_parents, frame_offsets = [], []
    for ee, path in zip(frames, paths):
        acc, parent = np.eye(4), -1  # the transform since the last movable joint's segment frame
        for j in path:
            if j.type not in _SUPPORTED:
                raise UnsupportedJointError(
                    f"urdf: joint {j.name!r} is of type {j.type!r} on the chain {base!r} -> {ee!r}; "
                    f"supported: {', '.join(_SUPPORTED)}"
                )
            acc = acc @ (np.eye(4) if j.origin is None else np.asarray(j.origin, dtype=np.float64))
            if j.type == "fixed":
                continue
            if j.name not in index:
                axis = np.asarray(j.axis if j.axis is not None else (1.0, 0.0, 0.0), dtype=np.float64)
                norm = np.linalg.norm(axis)
                if not np.isfinite(norm) or norm < 1e-9:
                    raise URDFError(f"urdf: joint {j.name!r} has a zero or invalid axis {axis.tolist()}")
                index[j.name] = len(joints)
                joints.append(j)
                axes.append(axis / norm)
                parents.append(parent)
                offsets.append(acc @ _homog(_rotation_z_to(axes[-1])))
            i = index[j.name]
            acc, parent = _homog(_rotation_z_to(axes[i])).T.copy(), i
        frame_parents.append(parent)
        frame_offsets.append(acc)
    return joints, axes, parents, offsets, frame_parents, frame_offsets


def _robot_from_paths(name, urdf_path, xml, base, frames, paths, dtype, device, urdf, frame_dim=False,
                      floating=False) -> Robot:
    ee = frames[0]
    chain_names, chain_types = [], []
    prismatic = []
    # Variables in order of the first chain joint they drive: name -> [type, lo, hi, vel, integral]
    variables: dict[str, list] = {}
    drive: list[tuple[str, float, float]] = []  # per chain joint: (variable, multiplier, offset)
    mimic: dict[str, tuple[str, float, float]] = {}
    movable, axes, parents, offsets, frame_parents, frame_offsets = _tree_joints(base, frames, paths)
    for j in movable:
        lo, hi, v = _own_limits(j)
        if j.mimic is None:
            leader, mult, off = j, 1.0, 0.0
        else:
            leader, mult, off = _root_leader(urdf, j, str(urdf_path))
            mimic[j.name] = (leader.name, mult, off)
        if leader.name not in variables:
            variables[leader.name] = [leader.type, *_own_limits(leader), True]
        var = variables[leader.name]
        if j is not leader:
            # the follower's limits, mapped back onto the leader: both must hold
            a, b = (lo - off) / mult, (hi - off) / mult
            var[1], var[2] = max(var[1], min(a, b)), min(var[2], max(a, b))
            var[3] = min(var[3], abs(v / mult))
            var[4] = var[4] and j.type == "continuous" and float(mult).is_integer()
            if var[1] > var[2]:
                raise URDFError(
                    f"urdf: joint {leader.name!r} cannot keep its mimic follower {j.name!r} inside its "
                    f"limits [{lo}, {hi}]: no value of {leader.name!r} satisfies both"
                )
        drive.append((leader.name, mult, off))
        chain_names.append(j.name)
        chain_types.append(j.type)
        prismatic.append(j.type == "prismatic")
    if not chain_names:
        raise URDFError(f"urdf: no movable joint between base {base!r} and ee {_shown(frames)}")
    names = list(variables)
    types = []
    for n in names:  # a continuous leader that must not be wrapped is a revolute joint without limits
        t, lo, hi, _, integral = variables[n]
        types.append("revolute" if t == "continuous" and not (integral and math.isinf(lo) and math.isinf(hi)) else t)
    chain_map = torch.zeros(len(chain_names), len(names), dtype=torch.float64)
    chain_offset = torch.zeros(len(chain_names), dtype=torch.float64)
    for i, (n, mult, off) in enumerate(drive):
        chain_map[i, names.index(n)] = mult
        chain_offset[i] = off
    constants = ChainConstants(
        frames=torch.tensor(np.stack(offsets + frame_offsets), dtype=torch.float64),
        prismatic=torch.tensor(prismatic, dtype=torch.bool),
        parents=tuple(parents),
        frame_parents=tuple(frame_parents),
    )
    chain = _build_pk_chain(paths, base, frames, dict(zip(chain_names, axes)))
    lower = [variables[n][1] for n in names]
    upper = [variables[n][2] for n in names]
    robot = Robot(
        name=name,
        urdf_path=urdf_path,
        urdf_xml=xml,
        base=base,
        ee=ee,
        joint_names=tuple(names),
        joint_types=tuple(types),
        lower=torch.tensor(lower, dtype=torch.float64),
        upper=torch.tensor(upper, dtype=torch.float64),
        lower64=tuple(lower),
        upper64=tuple(upper),
        velocity_limits=torch.tensor([variables[n][3] for n in names], dtype=torch.float64),
        chain_joint_names=tuple(chain_names),
        chain_joint_types=tuple(chain_types),
        chain_map=chain_map,
        chain_offset=chain_offset,
        locked=MappingProxyType({}),
        mimic=MappingProxyType(mimic),
        constants=constants,
        chain=chain,
        dtype=torch.float64,
        device=torch.device("cpu"),
        frames=tuple(frames),
        frame_dim=frame_dim,
        floating=floating,
    )
    zero = {n: lo for n, lo, hi in zip(names, lower, upper) if lo == hi}  # zero range: locked at that value
    if zero and len(zero) == len(names):
        raise URDFError(
            f"urdf: every movable joint between base {base!r} and ee {_shown(frames)} has zero range (lower == upper: "
            f"{', '.join(f'{n} = {v!r}' for n, v in zero.items())}); there is nothing to solve"
        )
    if zero:
        robot = lock_variables(robot, zero)
    robot = robot.to(dtype=dtype, device=device)
    chatter: list[str] = []
    try:
        with captured_stderr() as chatter:  # urdfdom's own lines: the first goes into the error
            robot.oracle  # Pinocchio must read the same URDF: fail here, not at the first solve
    except RobotError:  # the model's own verdict (a mimic leader above the base...): as it is
        raise
    except Exception as exc:  # Pinocchio raises plain ValueError/RuntimeError for bad XML
        raise URDFError(f"urdf: Pinocchio cannot build a model of {urdf_path}: {exc}{parser_complaint(chatter)}"
                        ) from exc
    return robot


def sub_robot(robot: Robot, frames: tuple[str, ...], frame_dim: bool) -> Robot:
    """The robot of some of ``robot``'s end frames (a group of :attr:`Robot.frame_groups`), or of any
    links of its URDF, on the same base (floating if its is), its locked joints kept, in its dtype
    and device: ``frame_dim=False`` for one frame on a fixed base gives the single-frame robot (the
    serial fast path). Built once per choice (kept on ``robot``, as its cached properties are)."""
    cache = robot.__dict__.setdefault("_sub_robots", {})
    key = (tuple(frames), frame_dim)
    if key not in cache:
        if robot.base_coordinates:
            raise RobotError(f"robot: {robot.name}'s solver view has no sub-robots; ask the robot you loaded")
        urdf = _read_urdf(robot.urdf_xml, robot.name)
        paths = [_chain_path(urdf, robot.base, f, robot.name) for f in frames]
        part = _robot_from_paths(robot.name, robot.urdf_path, robot.urdf_xml, robot.base, tuple(frames), paths,
                                 torch.float64, torch.device("cpu"), urdf, frame_dim=frame_dim,
                                 floating=robot.floating)
        locks = {n: v for n, v in robot.locked.items() if n in part.joint_names}
        cache[key] = (part.lock(locks) if locks else part).to(robot.dtype, robot.device)
    return cache[key]
