"""Reading a URDF as real robots publish it: mesh paths resolved, quirks normalised.

`UrdfSource` holds one URDF document and knows where its meshes are on disk:
- `package://pkg/path` and `package://path` URIs are resolved against the configured package
  root, else against the URDF's folder and its ancestors (the ROS convention without ROS);
- relative paths against the URDF's folder (and the `<mujoco><compiler meshdir=...>` of
  MuJoCo-flavoured URDFs);
- a path whose case differs from the disk's (`x.STL` in the URDF, `x.stl` on disk) is found by a
  case-insensitive match, component by component (harmless on macOS and Windows, fatal on Linux
  otherwise).

`clean_text()` is the document that the other readers (pytorch-kinematics, MuJoCo) get: floating
base joints and the world link above them are removed (the base is the robot's root link; the
model places it in the world), the `<mujoco>` extension is dropped and every mesh filename is the
resolved absolute path. Errors name the file, the element and the fix.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path


class RobotDescriptionError(RuntimeError):
    """A robot description (URDF or config) is missing, malformed or unusable; the message
    names the file, the element and how to fix it."""


def _case_insensitive(path: Path) -> Path | None:
    """The existing path that equals `path` up to the case of its components, or None."""
    if path.exists():
        return path
    parts = path.parts
    current = Path(parts[0])
    for part in parts[1:]:
        candidate = current / part
        if candidate.exists():
            current = candidate
            continue
        if not current.is_dir():
            return None
        matches = [c for c in current.iterdir() if c.name.lower() == part.lower()]
        if len(matches) != 1:
            return None
        current = matches[0]
    return current


@dataclass
class UrdfSource:
    """One URDF file and the rules that find its meshes."""

    path: Path
    package_root: Path | None = None
    text: str = field(init=False)
    root: ET.Element = field(init=False)

    def __post_init__(self) -> None:
        self.path = Path(self.path)
        if not self.path.is_file():
            raise RobotDescriptionError(f"URDF {self.path} not found: check the `urdf` entry of "
                                        "the robot config (absolute, relative to the config, or "
                                        "with $ROBOT_DESCRIPTIONS)")
        self.text = self.path.read_text(encoding="utf-8", errors="replace")
        try:
            self.root = ET.fromstring(self.text.encode())
        except ET.ParseError as exc:
            raise RobotDescriptionError(f"URDF {self.path} is not well-formed XML: {exc}") from exc
        if self.root.tag != "robot":
            raise RobotDescriptionError(f"URDF {self.path}: the document element is "
                                        f"<{self.root.tag}>, expected <robot>")
        compiler = self.root.find("mujoco/compiler")
        self._meshdir = compiler.get("meshdir") if compiler is not None else None

    @property
    def name(self) -> str:
        return self.root.get("name", self.path.stem)

    def resolve(self, filename: str) -> Path:
        """The file on disk for a mesh `filename` as written in the URDF."""
        base = self.path.parent
        candidates: list[Path] = []
        if filename.startswith("package://"):
            rest = filename[len("package://"):]
            tails = [rest]
            if "/" in rest:
                tails.append(rest.split("/", 1)[1])  # package://<package>/<path>
            roots = [self.package_root] if self.package_root is not None else \
                [base, *list(base.parents)[:3]]
            candidates = [Path(r) / t for r in roots if r is not None for t in tails]
        elif filename.startswith("file://"):
            candidates = [Path(filename[len("file://"):])]
        else:
            p = Path(filename)
            candidates = [p] if p.is_absolute() else [base / p]
            if self._meshdir and not p.is_absolute():
                candidates.append(base / self._meshdir / p)
                candidates.append(base / self._meshdir / p.name)
        for c in candidates:
            found = _case_insensitive(c.resolve() if c.is_absolute() else c.absolute())
            if found is not None and found.is_file():
                return found
        hint = ("set `package_root` in the robot config to the folder that holds the package"
                if filename.startswith("package://") else "check the path in the URDF")
        raise RobotDescriptionError(
            f"URDF {self.path}: mesh {filename!r} not found (tried {', '.join(map(str, candidates))}"
            f"); {hint}")

    def clean_text(self, geometry: bool = True, mujoco: str | None = None,
                   weld: tuple[str, str, str] | None = None) -> str:
        """The document for pytorch-kinematics and MuJoCo (see the module docstring).

        `geometry=False` drops every <visual> and <collision> element; `mujoco` is a
        `<compiler .../>` element to put in a `<mujoco>` extension; `weld = (base link, xyz,
        rpy)` adds a `world` link welded to the base at that pose (MuJoCo's URDF importer
        otherwise fuses the root into the world at the origin)."""
        root = ET.fromstring(self.text.encode())
        for ext in root.findall("mujoco"):
            root.remove(ext)
        floating = [j for j in root.findall("joint") if j.get("type") in ("floating", "planar")]
        for joint in floating:
            parent = joint.find("parent").get("link")
            root.remove(joint)
            others = [j for j in root.findall("joint") if j.find("parent").get("link") == parent]
            link = next((x for x in root.findall("link") if x.get("name") == parent), None)
            if link is not None and not others and len(link) == 0:
                root.remove(link)  # the empty `world` link above a floating base
        if not geometry:
            for link in root.findall("link"):
                for el in link.findall("visual") + link.findall("collision"):
                    link.remove(el)
        for mesh in root.iter("mesh"):
            mesh.set("filename", str(self.resolve(mesh.get("filename", ""))))
        if mujoco is not None:
            ext = ET.Element("mujoco")
            ext.append(ET.fromstring(mujoco))
            root.insert(0, ext)
        if weld is not None:
            base, xyz, rpy = weld
            root.insert(1, ET.fromstring('<link name="world"/>'))
            root.insert(2, ET.fromstring(
                f'<joint name="world_to_{base}" type="fixed"><parent link="world"/>'
                f'<child link="{base}"/><origin xyz="{xyz}" rpy="{rpy}"/></joint>'))
        return ET.tostring(root, encoding="unicode")

    def mimic_joints(self) -> dict[str, tuple[str, float, float]]:
        """`{joint: (master joint, multiplier, offset)}` for the URDF's mimic joints."""
        out = {}
        for joint in self.root.findall("joint"):
            mimic = joint.find("mimic")
            if mimic is not None:
                out[joint.get("name")] = (mimic.get("joint"), float(mimic.get("multiplier", 1.0)),
                                          float(mimic.get("offset", 0.0)))
        return out


_VAR = re.compile(r"\$(\w+)|\$\{(\w+)\}")


def expand_path(value: str, relative_to: Path, where: str) -> Path:
    """`value` with $VAR / ${VAR} expanded from the environment, made absolute relative to the
    folder `relative_to`. An unset variable is an error that says what to set."""
    import os

    def sub(match: re.Match) -> str:
        name = match.group(1) or match.group(2)
        if name not in os.environ:
            raise RobotDescriptionError(
                f"{where}: ${name} is not set; set it to the folder that holds your copy of the "
                f"robot descriptions (e.g. `export {name}=/path/to/robots`)")
        return os.environ[name]

    p = Path(_VAR.sub(sub, value)).expanduser()
    return p if p.is_absolute() else (relative_to / p)
