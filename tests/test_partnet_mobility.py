"""PartNet-Mobility as an outside source (sim.partnet_mobility, sim.external_objects), on a fake object written
here the way the dataset writes its files: y-up OBJ meshes under a root link ``base`` turned z-up by a fixed joint
(front toward -x there), a door on a revolute joint [0, pi/2] with a visual named ``handle-<k>``, a 8 mm button that
opens nothing, semantics.txt and meta.json -- committed to a throwaway git repository, extracted, located, listed."""

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from sim import partnet_mobility as pm

# mesh frame (y up, front toward +z): a carcass 0.6 wide, 0.8 tall, 0.4 deep; a door on its front hinged on its left
# edge (x = -0.3, z = 0.2), swinging out toward +z about -y; its handle near the free edge; a button on the carcass
BOXES = {
    "body": ((0.0, 0.0, 0.0), (0.6, 0.8, 0.4)),
    "door": ((0.0, 0.0, 0.21), (0.6, 0.8, 0.02)),
    "handle": ((0.24, 0.0, 0.235), (0.02, 0.12, 0.03)),
    "button": ((0.2, 0.3, 0.205), (0.03, 0.03, 0.01)),
}
HINGE = (-0.3, 0.0, 0.2)


def _obj(centre, size) -> str:
    import trimesh

    mesh = trimesh.creation.box(extents=size)
    mesh.apply_translation(centre)
    return trimesh.exchange.obj.export_obj(mesh, include_normals=False, include_texture=False)


def _visual(name, mesh, xyz="0 0 0"):
    element = f'<origin xyz="{xyz}"/><geometry><mesh filename="textured_objs/{mesh}.obj"/></geometry>'
    return f'<visual name="{name}">{element}</visual><collision>{element}</collision>'


def mobility_urdf(missing_mesh: bool = False) -> str:
    back = " ".join(f"{-v:g}" for v in HINGE)  # PartNet writes a child's visuals in the body frame, less the joint
    hinge = " ".join(f"{v:g}" for v in HINGE)
    extra = _visual("shelf-9", "missing") if missing_mesh else ""
    return f"""<?xml version="1.0" ?>
<robot name="partnet_0123456789abcdef">
  <link name="base"/>
  <link name="link_0">{_visual("door_surface-2", "door", back)}{_visual("handle-3", "handle", back)}</link>
  <joint name="joint_0" type="revolute"><origin xyz="{hinge}"/><axis xyz="0 -1 0"/>
    <child link="link_0"/><parent link="link_2"/><limit lower="0.0" upper="1.5707963267948966"/></joint>
  <link name="link_1">{_visual("button-4", "button")}</link>
  <joint name="joint_1" type="prismatic"><origin xyz="0 0 0"/><axis xyz="0 0 -1"/>
    <child link="link_1"/><parent link="link_2"/><limit lower="0" upper="0.008"/></joint>
  <link name="link_2">{_visual("base_body-1", "body")}{extra}</link>
  <joint name="joint_2" type="fixed"><origin rpy="1.570796326794897 0 -1.570796326794897" xyz="0 0 0"/>
    <child link="link_2"/><parent link="base"/></joint>
</robot>
"""


def write_object(folder: Path, anno_id: str, missing_mesh: bool = False) -> None:
    (folder / "textured_objs").mkdir(parents=True)
    for name, (centre, size) in BOXES.items():
        (folder / "textured_objs" / f"{name}.obj").write_text(_obj(centre, size))
    (folder / "mobility.urdf").write_text(mobility_urdf(missing_mesh))
    (folder / "meta.json").write_text(json.dumps({"model_cat": "StorageFurniture", "anno_id": anno_id}))
    (folder / "semantics.txt").write_text("link_0 hinge rotation_door\nlink_1 slider button\nlink_2 heavy body\n")
    (folder / "parts_render").mkdir()
    (folder / "parts_render" / "0.png").write_bytes(b"not needed")


def git(repo: Path, *args: str) -> str:
    command = ["git", "-C", str(repo), "-c", "user.name=t", "-c", "user.email=t@example.com", *args]
    return subprocess.run(command, check=True, capture_output=True, text=True).stdout.strip()


@pytest.fixture
def repository(tmp_path) -> tuple[Path, dict[str, str]]:
    """A git repository whose first commit holds object 99002 (under old/), and whose HEAD holds 99001 and a 99003
    that names a mesh it lacks, 99002 deleted. Returns (repo, {id: commit it is taken from})."""
    repo = tmp_path / "repo"
    repo.mkdir()
    git(repo, "init", "-q")
    write_object(repo / "old" / "99002", "99002")
    git(repo, "add", "-A")
    git(repo, "commit", "-q", "-m", "first")
    first = git(repo, "rev-parse", "HEAD")
    git(repo, "rm", "-r", "-q", "old")
    write_object(repo / "assets" / "99001", "99001")
    write_object(repo / "assets" / "99003", "99003", missing_mesh=True)
    git(repo, "add", "-A")
    git(repo, "commit", "-q", "-m", "second")
    return repo, {"99001": git(repo, "rev-parse", "HEAD"), "99002": first}


def test_objects_are_extracted_from_git_with_their_provenance(repository, tmp_path):
    repo, commits = repository
    messages = []
    out = tmp_path / "partnet"
    written = pm.extract_from_git(repo, out, log=messages.append)
    assert [f.name for f in written] == ["99001", "99002"]  # 99002 from the older commit
    assert any("99003" in m and "missing.obj" in m for m in messages), messages  # its mesh is not there: skipped
    for folder in written:
        record = json.loads((folder / "provenance.json").read_text())
        assert record["commit"] == commits[folder.name]
        assert record["repository"] == "repo"  # no remote: the folder's name
        assert record["path"] == {"99001": "assets/99001", "99002": "old/99002"}[folder.name]
        assert record["license"] == pm.LICENSE and "non-commercial" in record["license"]
        assert record["model_cat"] == "StorageFurniture"
        assert (folder / "mobility.urdf").is_file() and (folder / "textured_objs" / "handle.obj").is_file()
        assert not (folder / "parts_render").exists()
        assert (folder / pm.WRAPPER).is_file()
    assert pm.locate([out]) == [out.resolve() / "99001", out.resolve() / "99002"]
    assert pm.locate([out / "99002", tmp_path / "nowhere"]) == [out.resolve() / "99002"]  # an object folder itself


def test_locate_reads_the_environment_and_finds_nothing_quietly(tmp_path, monkeypatch):
    write_object(tmp_path / "a" / "5", "5")
    write_object(tmp_path / "b" / "5", "5")  # the same id again: the first root's
    write_object(tmp_path / "b" / "40", "40")
    monkeypatch.setenv(pm.ENV_VAR, f"{tmp_path / 'a'}{os.pathsep}{tmp_path / 'b'}")
    monkeypatch.setattr(pm, "DEFAULT_ROOT", tmp_path / "absent")
    assert pm.locate() == [tmp_path / "a" / "5", tmp_path / "b" / "40"]
    monkeypatch.delenv(pm.ENV_VAR)
    assert pm.locate() == []


def test_the_wrapper_stands_the_object_upright_at_its_real_size_front_toward_minus_y(tmp_path):
    from sim.articulated import load_model

    write_object(tmp_path / "7", "7")
    upright = pm.upright_urdf(tmp_path / "7", tmp_path / "elsewhere" / "7.urdf")  # meshes found from another folder
    np.testing.assert_allclose(upright.front_base, [-1.0, 0.0, 0.0])  # the dataset's front, measured
    assert upright.yaw == pytest.approx(np.pi / 2)
    model = load_model(upright.path)
    lo, hi = model.bounds_O
    assert np.linalg.norm(hi - lo) == pytest.approx(pm.REAL_DIAGONAL["StorageFurniture"], rel=1e-3)
    np.testing.assert_allclose([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]], 0.0, atol=1e-6)
    np.testing.assert_allclose(hi - lo, upright.size, atol=1e-3)
    scale = upright.scale
    np.testing.assert_allclose(hi - lo, scale * np.array([0.6, 0.45, 0.8]), atol=1e-6)  # width, depth, height
    door, button = model.parts
    assert door.named_handle and door.joint_type == "revolute" and door.limits == pytest.approx((0.0, np.pi / 2))
    np.testing.assert_allclose(door.normal_O, [0.0, -1.0, 0.0], atol=1e-6)  # the front faces -y
    np.testing.assert_allclose(abs(door.axis_O), [0.0, 0.0, 1.0], atol=1e-9)
    assert button.limits[1] == pytest.approx(0.008 * scale)  # prismatic limits scale with the lengths


def test_external_objects_lists_a_located_object_as_a_partnet_part(repository, tmp_path, monkeypatch):
    from sim import external_objects as ext
    from sim.articulated import load_model
    from sim.placement import natural_placement
    from sim.world import World

    monkeypatch.setattr(ext, "_synth_plan", lambda quick, seed: [])
    monkeypatch.setattr(ext, "MJCF_OBJECTS", ())
    repo, commits = repository
    found = tmp_path / "partnet"
    pm.extract_from_git(repo, found, log=lambda message: None)
    objects = ext.external_objects(tmp_path / "external", partnet_roots=[found])
    assert [o.name for o in objects] == ["partnet_storagefurniture_99001", "partnet_storagefurniture_99002"]
    obj = objects[0]
    assert obj.source == "partnet-mobility" and obj.format == "urdf" and obj.license == pm.LICENSE
    (door,) = obj.parts  # the button opens nothing
    assert door.joint == "joint_0" and door.link == "link_0" and door.joint_type == "revolute"
    assert door.closed == 0.0 and door.open == pytest.approx(np.pi / 2)
    assert door.handle == ("handle-3",) and door.handle_center[1] < 0  # on the front, toward -y
    assert obj.bounds[0][2] == pytest.approx(0.0, abs=1e-6)  # standing on z = 0
    # the cache: reused while the located set is the same; rebuilt when an object comes or goes
    monkeypatch.setattr(ext, "_partnet_object", lambda *a: pytest.fail("rebuilt an unchanged set"))
    assert ext.external_objects(tmp_path / "external", partnet_roots=[found]) == objects
    monkeypatch.undo()
    monkeypatch.setattr(ext, "_synth_plan", lambda quick, seed: [])
    monkeypatch.setattr(ext, "MJCF_OBJECTS", ())
    fewer = ext.external_objects(tmp_path / "external", partnet_roots=[found / "99001"])
    assert [o.name for o in fewer] == ["partnet_storagefurniture_99001"]
    # SAPIEN builds the wrapper where bench.open_external would stand it
    model = load_model(obj.path, closed={p.joint: p.closed for p in obj.parts})
    index = model.part_index("joint_0")
    world = World(model, natural_placement(model, index).world_config())
    frame = world.read_camera()
    assert np.isin(frame.segmentation, world.built.part_segmentation_ids[index]).sum() > 1000  # the door is in view
