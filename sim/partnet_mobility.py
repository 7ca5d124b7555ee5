"""PartNet-Mobility objects (SAPIEN's dataset) as an outside source: located at run time, never committed.

PartNet-Mobility's terms allow non-commercial research only (https://sapien.ucsd.edu/about); no file of it is part
of this repository. An object is a folder named by its id holding ``mobility.urdf``, ``meta.json`` (``model_cat``:
its category), ``semantics.txt`` (per link: joint kind and part label, "link_1 hinge rotation_door"),
``textured_objs/*.obj`` (+ ``.mtl``) and ``images/`` (their textures). A few objects are committed in public git
repositories (SAPIEN's own tests and tutorials): :func:`extract_from_git` copies them out of a clone (a bare one
will do) with a ``provenance.json``; :func:`locate` finds object folders under ``$AJAR_PARTNET_MOBILITY``
(``os.pathsep``-separated) and ``data/partnet-mobility`` -- a full download from sapien.ucsd.edu works too.

What the files are (measured with yourdfpy / sim.articulated and SAPIEN 3.0.3 on 40147, 41083, 45146, 45940
(StorageFurniture), 101773 (Oven), 179 (Chair), 7619 (Keyboard)):

- Frames: the meshes are y-up (ShapeNet's convention); the root link ``base`` holds the object through a fixed
  joint with ``rpy="pi/2 0 -pi/2"``, so in ``base`` z is up, the front (where doors and drawers open) faces -x,
  and the closed object's bounding box is centred on the origin (its bottom 0.5-0.8 below it).
- Sizes: normalised, every object's bounding box diagonal 2.0-2.1 (a 1.5 m tall StorageFurniture, an oven 1.3 m
  tall, 1.15 m wide). :data:`REAL_DIAGONAL` gives typical real diagonals per category.
- Joints: revolute with limits [0, upper] (also written "-0.0"), prismatic [0, upper], continuous (knobs, wheels,
  casters); closed at 0, where the meshes are. Handles are visuals named ``handle-<k>`` on the moving link.

:func:`upright_urdf` writes a wrapper URDF (a new root link, fixed to ``base`` through a joint that turns it about
z) in the convention of sim.external_objects: z up, front toward -y, the closed bounding box centred above the
origin, its bottom on z = 0, every length scaled to the category's real size (mesh ``scale``, origins, prismatic
limits). The front is measured, not assumed: the mean outward normal of the parts that open (sim.articulated),
rounded to the nearest of +-x, +-y; -x, the dataset's convention, where none faces sideways.

    .venv/bin/python -m sim.partnet_mobility --from-git CLONE [--from-git CLONE2] --out data/partnet-mobility

prints one line per object extracted (id, category, movable joints) and a JSON line last.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

LICENSE = "PartNet-Mobility terms of use: non-commercial research only (https://sapien.ucsd.edu/about)"
SOURCE = "partnet-mobility"
ENV_VAR = "AJAR_PARTNET_MOBILITY"
"""Folders (os.pathsep-separated) holding PartNet-Mobility object folders, or object folders themselves."""
DEFAULT_ROOT = Path(__file__).resolve().parents[1] / "data" / "partnet-mobility"
WRAPPER = "ajar.urdf"
"""The upright, real-size wrapper :func:`extract_from_git` writes beside each copied ``mobility.urdf``."""
WRAPPER_VERSION = "1"
"""Bump when what :func:`upright_urdf` writes for the same object changes (sim.external_objects' cache key)."""
SKIPPED_FOLDERS = ("parts_render", "parts_render_after_merging", "point_sample")
"""Not copied: per-part renders and point samples, of no use to a simulator (a third to a half of each folder)."""
REAL_DIAGONAL = {  # [m] typical bounding box diagonal of a real object of the category
    "StorageFurniture": 1.3,  # a 0.8 x 0.5 x 0.9 m base cabinet
    "Oven": 1.3,  # a 0.76 x 0.65 x 0.9 m range
    "Dishwasher": 1.2,  # 0.6 x 0.6 x 0.85 m
    "WashingMachine": 1.2,
    "Refrigerator": 2.0,  # 0.7 x 0.7 x 1.75 m
    "Microwave": 0.72,  # 0.5 x 0.4 x 0.3 m
    "Safe": 0.8,
    "Table": 1.6,  # a 1.2 x 0.7 x 0.75 m desk
    "Box": 0.5,
    "TrashCan": 0.75,
    "Toilet": 1.0,
    "Door": 2.3,  # 0.9 x 2.1 m with its frame
    "Window": 1.6,
    "Laptop": 0.45,
    "Chair": 1.3,
    "Keyboard": 0.47,
}
"""PartNet-Mobility normalises every object to a bounding box diagonal of about 2 (see the module docstring): a
category listed here is scaled to this diagonal, any other is left at the file's size (and says so)."""
OPENING_WORDS = ("door", "drawer", "lid", "flap", "shutter", "window", "cover", "board")
"""A movable joint whose part label (semantics.txt) contains one of these opens something; knobs, buttons, keys,
wheels, seats and handles do not. A folder without semantics.txt: every revolute or prismatic joint with travel."""
MIN_TRAVEL = {"revolute": 0.3, "prismatic": 0.03}
"""[rad, m in the file's units] less travel than this is a button or a latch, not something to open."""
FRONT_UNKNOWN = np.array([-1.0, 0.0, 0.0])
"""The front in ``base`` where no part that opens faces sideways (the dataset's convention, measured)."""


class PartNetError(ValueError):
    """A PartNet-Mobility folder that cannot be used: the message says which and why."""


# ------------------------------------------------------------------------------------------------ reading
def is_object(folder: Path) -> bool:
    """A PartNet-Mobility object folder: mobility.urdf and meta.json."""
    return (folder / "mobility.urdf").is_file() and (folder / "meta.json").is_file()


def object_id(folder: Path) -> str:
    """The object's id: its folder name (meta.json's anno_id can differ: 101773's says "1773")."""
    return Path(folder).name


def read_meta(folder: Path) -> dict:
    try:
        return json.loads((Path(folder) / "meta.json").read_text())
    except (OSError, ValueError) as err:
        raise PartNetError(f"{folder}: no readable meta.json ({err})") from err


def category(folder: Path) -> str:
    return str(read_meta(folder).get("model_cat", "unknown"))


def part_labels(folder: Path) -> dict[str, str]:
    """Link name -> part label from semantics.txt ("link_1 hinge rotation_door" -> rotation_door); {} without it."""
    path = Path(folder) / "semantics.txt"
    if not path.is_file():
        return {}
    labels = {}
    for line in path.read_text().splitlines():
        words = line.split()
        if len(words) >= 3:
            labels[words[0]] = words[2]
    return labels


def provenance(folder: Path) -> dict | None:
    path = Path(folder) / "provenance.json"
    try:
        return json.loads(path.read_text()) if path.is_file() else None
    except ValueError:
        return None


@dataclass(frozen=True)
class Joint:
    """One movable joint of a mobility.urdf, in the file's names and units."""

    name: str
    type: str
    """'revolute', 'prismatic' or 'continuous'."""
    child: str
    lower: float | None
    upper: float | None
    label: str
    """The child link's part label (semantics.txt), '' if none."""
    labelled: bool = True
    """The folder has a semantics.txt (then a joint whose child it does not list opens nothing: a chair's virtual
    seat-height link)."""

    @property
    def opens(self) -> bool:
        """A part to open: a door, drawer, lid... (OPENING_WORDS) with travel (MIN_TRAVEL); no continuous joint."""
        if self.type not in MIN_TRAVEL or self.lower is None or self.upper is None:
            return False
        if self.upper - self.lower < MIN_TRAVEL[self.type]:
            return False
        if not self.labelled:
            return True
        return any(word in self.label.lower() for word in OPENING_WORDS)


def movable_joints(folder: Path, urdf: Path | None = None) -> list[Joint]:
    """Every revolute, prismatic and continuous joint of the folder's mobility.urdf (or of ``urdf``), file order."""
    path = urdf if urdf is not None else Path(folder) / "mobility.urdf"
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as err:
        raise PartNetError(f"{path}: not a readable URDF ({err})") from err
    labels = part_labels(folder)
    joints = []
    for joint in root.iter("joint"):
        kind = joint.get("type")
        if kind not in ("revolute", "prismatic", "continuous"):
            continue
        child = joint.find("child").get("link")
        limit = joint.find("limit")
        lower = upper = None
        if limit is not None and kind != "continuous":
            lower, upper = float(limit.get("lower", "0")), float(limit.get("upper", "0"))
        joints.append(Joint(joint.get("name"), kind, child, lower, upper, labels.get(child, ""), bool(labels)))
    return joints


# ------------------------------------------------------------------------------------------------ locating
def default_roots() -> list[Path]:
    """$AJAR_PARTNET_MOBILITY's folders, then data/partnet-mobility of this checkout."""
    roots = [Path(p) for p in os.environ.get(ENV_VAR, "").split(os.pathsep) if p.strip()]
    return [*roots, DEFAULT_ROOT]


def locate(roots: list[Path] | tuple[Path, ...] | None = None) -> list[Path]:
    """The object folders under ``roots`` (default :func:`default_roots`): a root that is an object folder itself,
    else its subfolders that are; missing roots are skipped. An id found twice is taken from the first root. Sorted
    by id within each root; [] when there are none (callers that take the source as optional go on without it)."""
    found: dict[str, Path] = {}
    for root in default_roots() if roots is None else roots:
        root = Path(root)
        if is_object(root):
            candidates = [root]
        elif root.is_dir():
            candidates = sorted((p for p in root.iterdir() if p.is_dir() and is_object(p)), key=_id_order)
        else:
            continue
        for folder in candidates:
            found.setdefault(object_id(folder), folder.resolve())
    return list(found.values())


def _id_order(folder: Path) -> tuple:
    name = folder.name
    return (0, int(name), name) if name.isdigit() else (1, 0, name)


# ------------------------------------------------------------------------------------------------ upright wrapper
@dataclass(frozen=True)
class Upright:
    """What :func:`upright_urdf` wrote."""

    path: Path
    scale: float
    """Every length of mobility.urdf is multiplied by this in the wrapper."""
    yaw: float
    """[rad] the wrapper's turn of ``base`` about z (front measured in base -> -y)."""
    front_base: tuple[float, float, float]
    """The measured front direction in ``base`` (one of +-x, +-y)."""
    size: tuple[float, float, float]
    """[m] the closed object's bounding box extent in the wrapper's frame (x: width, y: depth, z: height)."""
    file_diagonal: float
    """[file units] the bounding box diagonal of mobility.urdf (about 2: normalised)."""


def upright_urdf(folder: Path, target: Path, scale: float | None = None) -> Upright:
    """Write ``target``: the folder's mobility.urdf turned and moved into sim.external_objects' convention (see
    the module docstring) and scaled by ``scale`` (default: to the category's REAL_DIAGONAL; 1 for a category not
    listed). Mesh paths are written relative to ``target``'s folder. PartNetError when the file cannot be loaded."""
    from sim.articulated import ModelError, load_urdf

    folder, target = Path(folder), Path(target)
    source = folder / "mobility.urdf"
    try:
        model = load_urdf(source)
    except ModelError as err:
        raise PartNetError(f"{folder}: {err}") from err
    lo, hi = model.bounds_O
    diagonal = float(np.linalg.norm(hi - lo))
    if scale is None:
        real = REAL_DIAGONAL.get(category(folder))
        scale = real / diagonal if real is not None and diagonal > 0 else 1.0
    opening = {j.name for j in movable_joints(folder) if j.opens}
    normals = [p.normal_O for p in model.parts if p.name in opening and np.hypot(*p.normal_O[:2]) >= 0.7]
    front = FRONT_UNKNOWN
    if normals:
        mean = np.mean(normals, axis=0)
        k = int(np.argmax(np.abs(mean[:2])))
        front = np.zeros(3)
        front[k] = np.sign(mean[k])
    yaw = float(-np.pi / 2 - np.arctan2(front[1], front[0]))
    yaw = float(np.arctan2(np.sin(yaw), np.cos(yaw)))
    R = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    turned = scale * corners @ R.T
    t_lo, t_hi = turned.min(axis=0), turned.max(axis=0)
    offset = np.array([-(t_lo[0] + t_hi[0]) / 2, -(t_lo[1] + t_hi[1]) / 2, -t_lo[2]])

    tree = ET.parse(source)
    root = tree.getroot()
    _scale_lengths(root, scale)
    for mesh in root.iter("mesh"):
        name = re.sub(r"^(package|file)://", "", mesh.get("filename", ""))
        found = folder / name if not Path(name).is_absolute() else Path(name)
        mesh.set("filename", os.path.relpath(found.resolve(), target.parent.resolve()))
    children = {j.find("child").get("link") for j in root.iter("joint")}
    (old_root,) = [link.get("name") for link in root.iter("link") if link.get("name") not in children]
    new_root = ET.Element("link", name="ajar_upright_root")
    joint = ET.Element("joint", name="ajar_upright", type="fixed")
    ET.SubElement(joint, "origin", xyz=" ".join(f"{v:.9g}" for v in offset), rpy=f"0 0 {yaw:.12g}")
    ET.SubElement(joint, "parent", link=new_root.get("name"))
    ET.SubElement(joint, "child", link=old_root)
    root.insert(0, joint)
    root.insert(0, new_root)
    root.set("name", f"partnet_{object_id(folder)}_{category(folder)}")
    note = (f" Written by sim.partnet_mobility (wrapper version {WRAPPER_VERSION}) from {source.name} of "
            f"PartNet-Mobility object {object_id(folder)}: turned {np.degrees(yaw):+.0f} deg about z (front toward "
            f"-y), scaled {scale:.4g}, bottom on z = 0. {LICENSE} ")  # fmt: skip
    root.insert(0, ET.Comment(note))
    ET.indent(tree, "  ")
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    tree.write(staging, encoding="utf-8", xml_declaration=True)
    os.replace(staging, target)
    size = tuple(round(float(v), 4) for v in t_hi - t_lo)
    return Upright(target, float(scale), yaw, tuple(float(v) for v in front), size, diagonal)


def _scale_lengths(root: ET.Element, s: float) -> None:
    """Multiply every length of a URDF by ``s``: origins, primitive sizes, mesh scales, prismatic limits, masses and
    inertias (as a solid of the same density)."""
    if s == 1.0:
        return

    def times(text: str | None, factor: float) -> str:
        return " ".join(f"{float(v) * factor:.9g}" for v in (text or "").split())

    for origin in root.iter("origin"):
        if origin.get("xyz"):
            origin.set("xyz", times(origin.get("xyz"), s))
    for tag, attributes in (("box", ("size",)), ("sphere", ("radius",)), ("cylinder", ("radius", "length")),
                            ("capsule", ("radius", "length"))):  # fmt: skip
        for element in root.iter(tag):
            for attribute in attributes:
                if element.get(attribute):
                    element.set(attribute, times(element.get(attribute), s))
    for mesh in root.iter("mesh"):
        mesh.set("scale", times(mesh.get("scale") or "1 1 1", s))
    for joint in root.iter("joint"):
        limit = joint.find("limit")
        if joint.get("type") == "prismatic" and limit is not None:
            for attribute in ("lower", "upper"):
                if limit.get(attribute) is not None:
                    limit.set(attribute, times(limit.get(attribute), s))
    for inertial in root.iter("inertial"):
        mass = inertial.find("mass")
        if mass is not None and mass.get("value"):
            mass.set("value", times(mass.get("value"), s**3))
        inertia = inertial.find("inertia")
        if inertia is not None:
            for key, value in list(inertia.attrib.items()):
                inertia.set(key, times(value, s**5))


# ------------------------------------------------------------------------------------------------ from git
@dataclass(frozen=True)
class _Candidate:
    commit: str
    path: str
    """The object folder in the commit's tree."""


def _git(git_dir: Path, *args: str, input: bytes | None = None) -> bytes:
    run = subprocess.run(["git", f"--git-dir={git_dir}", *args], input=input, capture_output=True, check=False)
    if run.returncode != 0:
        raise PartNetError(f"{git_dir}: git {' '.join(args)} failed: {run.stderr.decode(errors='replace').strip()}")
    return run.stdout


def _git_dir(git_dir: Path) -> Path:
    """A clone's git directory: the folder itself when bare, else its .git."""
    git_dir = Path(git_dir)
    if (git_dir / ".git").exists():
        return git_dir / ".git"
    if not (git_dir / "objects").is_dir():
        raise PartNetError(f"{git_dir}: not a git repository (no objects/ and no .git/)")
    return git_dir


def _repository_name(git_dir: Path) -> str:
    """remote.origin.url, else the folder's name as owner/name (the mirrors' owner+name, or a clone's folder)."""
    run = subprocess.run(["git", f"--git-dir={git_dir}", "config", "--get", "remote.origin.url"],
                         capture_output=True, text=True, check=False)  # fmt: skip
    if run.returncode == 0 and run.stdout.strip():
        return run.stdout.strip()
    folder = git_dir.parent if git_dir.name in (".git", "repo") else git_dir
    return folder.name.replace("+", "/")


def _candidates(git_dir: Path) -> dict[str, list[_Candidate]]:
    """Object id -> where its folder is, HEAD's first, then the other commits that changed a mobility.urdf (newest
    first): every folder with mobility.urdf and meta.json."""
    head = _git(git_dir, "rev-parse", "HEAD").decode().strip()
    commits = [head]
    for commit in _git(git_dir, "log", "--all", "--format=%H", "--", "*mobility.urdf").decode().split():
        if commit not in commits:
            commits.append(commit)
    found: dict[str, list[_Candidate]] = {}
    seen: set[tuple[str, str]] = set()  # (folder path, mobility.urdf blob): the same files at another commit
    for commit in commits:
        listing = _git(git_dir, "ls-tree", "-r", commit).decode().splitlines()
        blobs = {line.split("\t", 1)[1]: line.split()[2] for line in listing if "\t" in line}
        for path, blob in blobs.items():
            if not path.endswith("/mobility.urdf") and path != "mobility.urdf":
                continue
            folder = path.rsplit("/", 1)[0] if "/" in path else ""
            if f"{folder}/meta.json".lstrip("/") not in blobs or (folder, blob) in seen:
                continue
            seen.add((folder, blob))
            found.setdefault(folder.rsplit("/", 1)[-1] or git_dir.name, []).append(_Candidate(commit, folder))
    return found


def _present(git_dir: Path, shas: list[str]) -> list[bool]:
    """Per object id: is the object in the repository (a snapshot may lack its largest blobs)?"""
    if not shas:
        return []
    out = _git(git_dir, "cat-file", "--batch-check=%(objecttype)", input="".join(f"{s}\n" for s in shas).encode())
    return [line.endswith("blob") for line in out.decode().splitlines()]


def _blob_texts(git_dir: Path, shas: list[str]) -> list[bytes]:
    """The contents of the blobs, in order (one git cat-file --batch)."""
    out = _git(git_dir, "cat-file", "--batch", input="".join(f"{s}\n" for s in shas).encode())
    texts, at = [], 0
    for _ in shas:
        end = out.index(b"\n", at)
        size = int(out[at:end].split()[2])
        texts.append(out[end + 1 : end + 1 + size])
        at = end + 1 + size + 1
    return texts


def _tree_files(git_dir: Path, candidate: _Candidate) -> dict[str, str]:
    """Path relative to the object folder -> blob sha, for the candidate's folder."""
    prefix = f"{candidate.path}/" if candidate.path else ""
    listing = _git(git_dir, "ls-tree", "-r", candidate.commit, "--", candidate.path or ".").decode().splitlines()
    files = {}
    for line in listing:
        meta, path = line.split("\t", 1)
        if meta.split()[1] == "blob" and path.startswith(prefix):
            files[path[len(prefix) :]] = meta.split()[2]
    return files


def _missing_meshes(git_dir: Path, files: dict[str, str], urdf_text: bytes) -> list[str]:
    """The mesh files mobility.urdf names that the tree lacks or whose blobs are absent."""
    root = ET.fromstring(urdf_text)
    names = sorted(
        {os.path.normpath(re.sub(r"^(package|file)://", "", m.get("filename", ""))) for m in root.iter("mesh")}
    )
    listed = [n for n in names if n in files]
    present = dict(zip(listed, _present(git_dir, [files[n] for n in listed]), strict=True))
    return [n for n in names if not present.get(n, False)]


def _some(names: list[str], n: int = 3) -> str:
    return ", ".join(names[:n]) + (", ..." if len(names) > n else "")


def extract_from_git(git_dir: Path, out_dir: Path, log=None) -> list[Path]:
    """Copy every PartNet-Mobility object folder of a git clone (bare or not) into ``out_dir / <id>``: HEAD's, and
    those of other commits that changed a mobility.urdf (an object found at several commits is taken from the
    newest whose meshes are all there). Skipped, and said on ``log`` (default stderr): an object whose meshes are
    not in the snapshot (large blobs may be absent), an id already in ``out_dir`` from another repository. Copies
    all but SKIPPED_FOLDERS, writes ``provenance.json`` (repository, commit, path, license, model_cat) and the
    upright wrapper (WRAPPER, :func:`upright_urdf`). Returns the folders written."""
    log = log if log is not None else (lambda message: print(message, file=sys.stderr))
    git_dir = _git_dir(git_dir)
    out_dir = Path(out_dir)
    repository = _repository_name(git_dir)
    written = []
    for anno_id, candidates in sorted(_candidates(git_dir).items()):
        chosen = None
        for candidate in candidates:
            files = _tree_files(git_dir, candidate)
            missing = _missing_meshes(git_dir, files, _blob_texts(git_dir, [files["mobility.urdf"]])[0])
            if not missing:
                chosen = (candidate, files)
                break
            log(f"[partnet_mobility] {repository} {candidate.commit[:10]}:{candidate.path}: {len(missing)} mesh "
                f"file(s) not in the snapshot ({_some(missing)}): skipped")  # fmt: skip
        if chosen is None:
            continue
        candidate, files = chosen
        folder = out_dir / anno_id
        earlier = provenance(folder)
        if earlier is not None and earlier.get("repository") != repository and folder not in written:
            log(f"[partnet_mobility] {anno_id}: already extracted from {earlier.get('repository')}: skipped")
            continue
        keep = {p: s for p, s in files.items() if p.split("/", 1)[0] not in SKIPPED_FOLDERS}
        shas = list(keep.values())
        present = _present(git_dir, shas)
        absent = [p for p, ok in zip(keep, present, strict=True) if not ok]
        if absent:
            log(f"[partnet_mobility] {anno_id}: {len(absent)} file(s) besides the meshes not in the snapshot, left "
                f"out ({_some(absent)})")  # fmt: skip
        keep = {p: s for p, s, ok in zip(keep, shas, present, strict=True) if ok}
        staging = out_dir / f".{anno_id}.partial"
        shutil.rmtree(staging, ignore_errors=True)
        for (relative, _), text in zip(keep.items(), _blob_texts(git_dir, list(keep.values())), strict=True):
            (staging / relative).parent.mkdir(parents=True, exist_ok=True)
            (staging / relative).write_bytes(text)
        meta = read_meta(staging)
        record = {
            "repository": repository,
            "commit": candidate.commit,
            "path": candidate.path,
            "license": LICENSE,
            "model_cat": meta.get("model_cat", "unknown"),
            "anno_id": str(meta.get("anno_id", anno_id)),
        }
        (staging / "provenance.json").write_text(json.dumps(record, indent=1) + "\n")
        shutil.rmtree(folder, ignore_errors=True)
        staging.rename(folder)
        if not any(j.opens for j in movable_joints(folder)):
            log(f"[partnet_mobility] {anno_id} ({record['model_cat']}): no part that opens, no upright wrapper")
        else:
            try:
                upright_urdf(folder, folder / WRAPPER)
            except PartNetError as err:
                log(f"[partnet_mobility] {anno_id}: no upright wrapper ({err})")
        written.append(folder)
    return written


# ------------------------------------------------------------------------------------------------ CLI
@dataclass
class Args:
    from_git: Annotated[tuple[Path, ...], tyro.conf.UseAppendAction] = ()
    """Git clones (bare or not) to copy PartNet-Mobility objects out of (repeat the flag for several)."""
    out: Path = Path("data/partnet-mobility")
    """Where the objects go (one folder per id; data/ is not committed)."""


def describe(folder: Path) -> str:
    """One line: id, category, the joints that open (type, label, range) and a count of the other movable ones."""
    joints = movable_joints(folder)
    opening = [f"{j.name} {j.type} {j.label or '?'} [{j.lower:g}, {j.upper:g}]" for j in joints if j.opens]
    others: dict[str, int] = {}
    for j in joints:
        if not j.opens:
            key = f"{j.type} {j.label or '?'}"
            others[key] = others.get(key, 0) + 1
    rest = ", ".join(f"{n} {key}" for key, n in others.items())
    text = "; ".join(opening) if opening else "nothing that opens"
    return f"{object_id(folder):>8s}  {category(folder):18s} {text}{f'  (also {rest})' if rest else ''}"


def main(args: Args) -> dict:
    written: list[Path] = []
    for git_dir in args.from_git:
        written += extract_from_git(git_dir, args.out)
    for folder in written:
        print(describe(folder))
    summary = {
        "extracted": len(written),
        "objects": [
            {
                "id": object_id(f),
                "category": category(f),
                "commit": (provenance(f) or {}).get("commit"),
                "opening_joints": [j.name for j in movable_joints(f) if j.opens],
            }
            for f in written
        ],  # fmt: skip
        "out": str(args.out),
    }
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main(tyro.cli(Args))
