"""Reading a robot description file into URDF text: a plain URDF, a xacro file expanded, and the
refusal of xacro left in a plain URDF (which URDF parsers skip silently, dropping what it made).

>>> xml = read_description(Path("arm.urdf.xacro"), package_dirs=["~/ws/src"])   # expanded URDF text

A ``.xacro`` file is expanded with the ``xacro`` package (``pip install 'batchik[xacro]'``), the
one ROS maintains, run without ROS: ``$(find PKG)`` and ``package://PKG/...`` in include filenames
resolve to ``DIR/PKG`` for the first of ``package_dirs`` that has it (or to a given directory
named ``PKG`` itself; ``$(find PKG)`` then asks a sourced ROS 2 workspace, where there is one).
xacro has no hook for package look-ups, so while a file is expanded its ``$(find)`` function and
include-path function are swapped for these (under a lock: xacro keeps its state in module
globals), and restored afterwards.
"""

from __future__ import annotations

import contextlib
import os
import re
import threading
from collections.abc import Iterable
from pathlib import Path

from .errors import InputError, InputTypeError, URDFError
from .registry import example_robot_data_dir

__all__ = ["DESCRIPTION_SUFFIXES", "check_package_dirs", "expand_xacro", "find_package", "read_description",
           "refuse_xacro", "mesh_package_dirs"]

DESCRIPTION_SUFFIXES = (".urdf", ".xacro")
"""File suffixes :func:`batchik.load_robot` takes for a description file (``arm.urdf.xacro`` is a xacro)."""

_PACKAGE = "package://"
_XACRO_LOCK = threading.Lock()
_HINT = ("name the file .xacro so that batchik expands it (load_robot(path, package_dirs=[...]), "
         "batchik --package-dir DIR), or expand it first: xacro FILE > robot.urdf")


def check_package_dirs(package_dirs) -> tuple[Path, ...]:
    """``package_dirs`` (None, one directory, or an iterable of them) as a tuple of existing
    directories; :class:`~batchik.errors.InputError` naming the first that is not one."""
    if package_dirs is None:
        return ()
    if isinstance(package_dirs, (str, os.PathLike)):
        package_dirs = [package_dirs]
    if not isinstance(package_dirs, Iterable):
        raise InputTypeError(f"package_dirs: expected a directory or a list of them, got {type(package_dirs).__name__}",
                             argument="package_dirs")
    out = []
    for d in package_dirs:
        if not isinstance(d, (str, os.PathLike)):
            raise InputTypeError(f"package_dirs: expected directory paths, got a {type(d).__name__}",
                                 argument="package_dirs")
        p = Path(d).expanduser()
        if not p.is_dir():
            raise InputError(f"package_dirs: {str(d)!r} is not a directory", argument="package_dirs")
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


def read_description(path: Path, package_dirs=None) -> str:
    """The URDF text of the description file ``path``: a ``.xacro`` file expanded (see the module
    docstring), a plain URDF as it is, unless it holds xacro (then :class:`URDFError`)."""
    path = Path(path)
    dirs = check_package_dirs(package_dirs)
    if path.suffix.lower() == ".xacro":
        return expand_xacro(path, dirs)
    try:
        xml = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise URDFError(f"robot: cannot read {str(path)!r}: {exc}") from exc
    refuse_xacro(xml, str(path))
    return xml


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


def expand_xacro(path: Path, package_dirs: Iterable[Path] = ()) -> str:
    """The URDF text of the xacro file ``path``, packages found in ``package_dirs``."""
    try:
        import xacro
        from xacro import substitution_args
    except ImportError as exc:
        raise ImportError(f"robot: {str(path)!r} is a xacro file; expanding it needs the xacro package: "
                          "pip install 'batchik[xacro]'") from exc
    path = Path(path).resolve()
    if not path.is_file():
        raise URDFError(f"robot: xacro file {str(path)!r} does not exist")
    dirs = tuple(package_dirs)
    own_abs, own_find = xacro.abs_filename_spec, substitution_args._eval_find

    def find(pkg: str) -> str:
        try:
            return str(find_package(pkg, dirs))
        except URDFError:
            try:
                return own_find(pkg)  # a sourced ROS 2 workspace (ament), where there is one
            except Exception:
                pass
            raise

    def include_path(spec: str) -> str:
        if spec.startswith(_PACKAGE):
            pkg, _, rest = spec[len(_PACKAGE):].partition("/")
            return str(find_package(pkg, dirs) / rest)
        return own_abs(spec)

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
            cause = getattr(exc, "exc", None)
            if isinstance(cause, URDFError):  # a package not found, wrapped by xacro
                raise cause from None
            raise URDFError(f"robot: cannot expand xacro file {str(path)!r}: {' '.join(str(exc).split())}") from exc
        finally:
            xacro.all_includes.clear()


@contextlib.contextmanager
def _swapped(module, name: str, value):
    before = getattr(module, name)
    setattr(module, name, value)
    try:
        yield
    finally:
        setattr(module, name, before)


def mesh_package_dirs(urdf_path: Path | None) -> list[str]:
    """Folders ``package://`` mesh paths are resolved against (Pinocchio's ``package_dirs``):
    example-robot-data's ``share`` folder (its URDFs say ``package://example-robot-data/robots/...``)
    and, for a URDF file, the folders above it (``package://my_robot/meshes/...`` beside
    ``my_robot/urdf/x.urdf``)."""
    dirs = [str(example_robot_data_dir().parent.parent)]
    if urdf_path is not None:
        p = Path(urdf_path).resolve().parent
        dirs += [str(p), str(p.parent), str(p.parent.parent)]
    return dirs
