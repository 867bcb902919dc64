"""The sample AMBF scene (launch_config/adf/) against what AMBF's ADF 1.0 loader requires.

Each rule below is a fact about AMBF (branch ambf-2.0) with where it comes from:

* ``afFramework.cpp ~5670-5694`` (afWorld::createFromAttribs) and the behaviour observed with a real
  build (../shared/DESIGN.md, "Behaviour of AMBF"), quoted in issue 13;
* ``adf_loader_1_0.cpp`` (adf_loader/version_1_0/, read at WPI-AIM/ambf commit 00de075), by
  function: what each loader reads with ``.as<...>()`` (yaml-cpp throws on a missing key, and
  AMBF's file loaders catch that and drop the whole file) or refuses with ``return 0``.

:func:`scene_problems` checks a launch file and everything it refers to and returns one line per
broken rule (file, key, rule, source); the tests run it on the shipped scene (no problem) and on
copies broken one rule at a time (exactly that problem is reported).
"""

import shutil
from pathlib import Path

import pytest
import yaml

ADF = Path(__file__).resolve().parents[1] / "launch_config" / "adf"
LOADER = "adf_loader_1_0.cpp"

# --------------------------------------------------------------------------- the facts
#: afWorld::createFromAttribs leaves envModel unset unless the world ADF has `environment:` or
#: `enclosure:`, then calls envModel->addLight: segfault, headless and with the GUI
WORLD_NEEDS_ENV = "afFramework.cpp ~5670 (afWorld::createFromAttribs) then envModel->addLight ~5694: segfault"
#: `enclosure:` alone: createDefaultWorld loads shaders without a GL context, a crash headless
ENCLOSURE_HEADLESS = "afFramework.cpp ~5670 createDefaultWorld (issue 13, observed with ambf_simulator -g false)"
#: `environment:` naming an ADF with `bodies: []`, `joints: []` loads headless and under Xvfb
EMPTY_ENV_LOADS = "observed with ambf-2.0 headless and under Xvfb (DESIGN.md, issue 13)"
#: loadLaunchFileAttribs returns 0 unless all four keys are defined
LAUNCH_KEYS = f"{LOADER} ADFLoader_1_0::loadLaunchFileAttribs (return 0 without the key)"
#: loadWorldAttribs: `environment` path resolved against the world file's folder, then
#: loadModelAttribs(file), which returns 0 for a null document (empty / comments only); only then
#: m_environmentModel.m_use = true
ENV_RESOLVE = f"{LOADER} ADFLoader_1_0::loadWorldAttribs (environmentFilepath.resolvePath(world folder))"
MODEL_NOT_NULL = f"{LOADER} ADFLoader_1_0::loadModelAttribs (\"MODEL'S YAML CONFIG DATA IS NULL\", return 0)"
#: loadWorldAttribs: enclosure length/width/height, gravity x/y/z read with .as<double>()
WORLD_VALUES = f"{LOADER} ADFLoader_1_0::loadWorldAttribs (.as<double>() / .as<uint>())"
#: ADFUtils::positionFromNode reads x, y, z; rotationFromNode r, p, y (all .as<double>())
XYZ = f"{LOADER} ADFUtils::positionFromNode (x, y, z .as<double>())"
RPY = f"{LOADER} ADFUtils::rotationFromNode (r, p, y .as<double>())"
#: loadWorldAttribs / loadModelAttribs look up each listed identifier as a key of the same file
IDENTIFIERS = f"{LOADER} loadWorldAttribs / loadModelAttribs (node[identifier] for each listed name)"
#: loadLightAttribs: location, direction through positionFromNode; shadow quality .as<uint>() 0-5
LIGHT = f"{LOADER} ADFLoader_1_0::loadLightAttribs"
#: loadCameraAttribs: location / look at / up through positionFromNode; clipping plane near+far,
#: publish image/depth resolution width+height read with .as<double>()
CAMERA = f"{LOADER} ADFLoader_1_0::loadCameraAttribs"
#: getInertialAttrisFromNode: "WARNING: Body's mass is not defined, ignoring!"
MASS = f"{LOADER} ADFUtils::getInertialAttrisFromNode (mass not defined: ignored)"
#: getKinematicAttribsFromNode: location.position and location.orientation
LOCATION = f"{LOADER} ADFUtils::getKinematicAttribsFromNode (location position / orientation)"
#: getVisualAttribsFromNode: `shape` + `geometry`, or `compound shape` items with shape, geometry,
#: offset, or `mesh`; copyPrimitiveShapeData reads the geometry keys of the shape type
VISUAL = f"{LOADER} ADFUtils::getVisualAttribsFromNode / copyPrimitiveShapeData"
#: getCollisionAttribsFromNode: `collision shape` + `collision geometry` (or compound / mesh)
COLLISION = f"{LOADER} ADFUtils::getCollisionAttribsFromNode / copyPrimitiveShapeData"
#: loadTeleRoboticUnitsAttribs reads node["input devices"]; a null document is refused
INPUT_DEVICES = f"{LOADER} ADFLoader_1_0::loadTeleRoboticUnitsAttribs"
#: a position command on a mass-0 body puts it exactly at the pose; with mass it sags (m g / P)
KINEMATIC = "DESIGN.md (observed): TYPE_POSITION on a mass-0 body is exact; with mass AMBF's PD sags"

#: copyPrimitiveShapeData: the geometry keys each primitive reads (.as<double>())
SHAPE_KEYS = {"box": ("x", "y", "z"), "sphere": ("radius",), "cylinder": ("radius", "height"),
              "capsule": ("radius", "height"), "cone": ("radius", "height"), "plane": ("normal", "offset")}


# --------------------------------------------------------------------------- the checker
def _load(path, problems, source):
    """The YAML document of ``path`` (a mapping), or None with a problem line."""
    try:
        doc = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as e:
        problems.append(f"{path}: cannot be read as YAML ({type(e).__name__}) [{source}]")
        return None
    if not isinstance(doc, dict):
        problems.append(f"{path}: the document is {'empty (null)' if doc is None else type(doc).__name__}, "
                        f"not a mapping [{source}]")
        return None
    return doc


def _need(problems, where, node, keys, source):
    for k in keys:
        if not isinstance(node, dict) or k not in node:
            problems.append(f"{where}: missing key {k!r} [{source}]")


def _number(problems, where, value, source, integer=False, lo=None, hi=None):
    ok = isinstance(value, int if integer else (int, float)) and not isinstance(value, bool)
    if ok and lo is not None and value < lo or ok and hi is not None and value > hi:
        ok = False
    if not ok:
        problems.append(f"{where}: {value!r} is not {'an integer' if integer else 'a number'}"
                        + (f" in [{lo}, {hi}]" if lo is not None else "") + f" [{source}]")


def _vector(problems, where, node, keys, source):
    if not isinstance(node, dict):
        problems.append(f"{where}: not a mapping with {', '.join(keys)} [{source}]")
        return
    for k in keys:
        if k not in node:
            problems.append(f"{where}: missing key {k!r} [{source}]")
        else:
            _number(problems, f"{where}.{k}", node[k], source)


def _identifiers(problems, path, doc, list_key, source=IDENTIFIERS):
    names = doc.get(list_key) or []
    if not isinstance(names, list):
        problems.append(f"{path}: {list_key!r} is not a list [{source}]")
        return []
    for n in names:
        if n not in doc:
            problems.append(f"{path}: {list_key} lists {n!r}, which is not a key of the file [{source}]")
    return [n for n in names if n in doc]


def _shape(problems, where, shape, geometry, source):
    kind = str(shape).lower()
    if kind not in SHAPE_KEYS:
        problems.append(f"{where}: unknown shape {shape!r} (AMBF knows {', '.join(SHAPE_KEYS)}) [{source}]")
        return
    _need(problems, f"{where} geometry", geometry, SHAPE_KEYS[kind], source)


def _check_body(problems, path, ident, b):
    where = f"{path}: {ident}"
    if "mass" not in b:
        problems.append(f"{where}: missing key 'mass' [{MASS}]")
    elif b["mass"] != 0:
        problems.append(f"{where}: mass {b['mass']!r}: a tracked body must be mass 0 [{KINEMATIC}]")
    _need(problems, where, b, ["location"], LOCATION)
    loc = b.get("location") or {}
    _need(problems, f"{where}.location", loc, ["position", "orientation"], LOCATION)
    if "position" in loc:
        _vector(problems, f"{where}.location.position", loc["position"], "xyz", XYZ)
    if "orientation" in loc:
        _vector(problems, f"{where}.location.orientation", loc["orientation"], "rpy", RPY)
    if "shape" in b:
        _shape(problems, f"{where}.shape", b["shape"], b.get("geometry"), VISUAL)
    elif "compound shape" in b:
        for i, item in enumerate(b["compound shape"] or []):
            _need(problems, f"{where}.compound shape[{i}]", item, ["shape", "geometry", "offset"], VISUAL)
            if isinstance(item, dict) and "shape" in item:
                _shape(problems, f"{where}.compound shape[{i}]", item["shape"], item.get("geometry"), VISUAL)
    elif "mesh" not in b:
        problems.append(f"{where}: no 'shape', 'compound shape' or 'mesh' [{VISUAL}]")
    if "collision shape" in b:
        _shape(problems, f"{where}.collision shape", b["collision shape"], b.get("collision geometry"), COLLISION)
    elif not ({"compound collision shape", "collision mesh", "mesh"} & set(b)):
        problems.append(f"{where}: no collision shape ('collision shape' + 'collision geometry') [{COLLISION}]")


def _check_camera(problems, path, ident, c):
    where = f"{path}: {ident}"
    for k in ("location", "look at", "up"):
        if k not in c:
            problems.append(f"{where}: missing key {k!r} [{CAMERA}]")
        else:
            _vector(problems, f"{where}.{k}", c[k], "xyz", XYZ)
    if "clipping plane" in c:
        _vector(problems, f"{where}.clipping plane", c["clipping plane"], ("near", "far"), CAMERA)
    if "field view angle" in c:
        _number(problems, f"{where}.field view angle", c["field view angle"], CAMERA)
    for k in ("publish image resolution", "publish depth resolution"):
        if k in c:
            _vector(problems, f"{where}.{k}", c[k], ("width", "height"), CAMERA)
    for k in ("publish image interval", "publish depth interval", "monitor"):
        if k in c:
            _number(problems, f"{where}.{k}", c[k], CAMERA, integer=True, lo=0, hi=2**32 - 1)


def _check_light(problems, path, ident, light):
    where = f"{path}: {ident}"
    for k in ("location", "direction"):
        if k not in light:
            problems.append(f"{where}: missing key {k!r} [{LIGHT}]")
        else:
            _vector(problems, f"{where}.{k}", light[k], "xyz", XYZ)
    if "shadow quality" in light:
        _number(problems, f"{where}.shadow quality", light["shadow quality"], LIGHT, integer=True, lo=0, hi=5)


def _check_multibody(problems, path, tracked=True):
    doc = _load(path, problems, MODEL_NOT_NULL)
    if doc is None:
        return None
    for ident in _identifiers(problems, path, doc, "bodies"):
        if isinstance(doc[ident], dict):
            if tracked:
                _check_body(problems, path, ident, doc[ident])
        else:
            problems.append(f"{path}: {ident} is not a mapping [{LOADER} loadRigidBodyAttribs]")
    _identifiers(problems, path, doc, "joints")
    return doc


def scene_problems(launch_path):
    """Problems of an AMBF launch file and the files it names, one line each: ``file: key: what
    [AMBF source]``. launch_path: the ADF launch file (relative paths in it are resolved against
    its folder). Returns an empty list for a scene AMBF's ADF 1.0 loader takes."""
    problems = []
    launch_path = Path(launch_path)
    launch = _load(launch_path, problems, LAUNCH_KEYS)
    if launch is None:
        return problems
    _need(problems, str(launch_path), launch,
          ["world config", "input devices config", "color config", "multibody configs"], LAUNCH_KEYS)
    folder = launch_path.parent
    for key in ("color config", "input devices config"):
        if key in launch:
            doc = _load(folder / launch[key], problems, LAUNCH_KEYS)
            if key == "input devices config" and doc is not None:
                _need(problems, str(folder / launch[key]), doc, ["input devices"], INPUT_DEVICES)
    multibodies = [folder / f for f in launch.get("multibody configs") or []]
    for f in multibodies:
        _check_multibody(problems, f)
    if "world config" not in launch:
        return problems
    world_path = folder / launch["world config"]
    world = _load(world_path, problems, WORLD_NEEDS_ENV)
    if world is None:
        return problems
    if "environment" not in world:
        if "enclosure" in world:
            problems.append(f"{world_path}: 'enclosure' without 'environment' crashes AMBF headless "
                            f"[{ENCLOSURE_HEADLESS}]")
        else:
            problems.append(f"{world_path}: missing key 'environment' (AMBF segfaults on a world with neither "
                            f"'environment' nor 'enclosure') [{WORLD_NEEDS_ENV}]")
    else:
        env_path = world_path.parent / str(world["environment"])
        if not env_path.is_file():
            problems.append(f"{world_path}: environment: no file {env_path} [{ENV_RESOLVE}]")
        elif env_path.resolve() in {m.resolve() for m in multibodies}:
            problems.append(f"{world_path}: environment: {env_path.name} is also a multibody config, its bodies "
                            f"would be created twice [{ENV_RESOLVE}]")
        else:
            env = _check_multibody(problems, env_path, tracked=False)
            if env is not None and (env.get("bodies") != [] or env.get("joints") != []):
                problems.append(f"{env_path}: an environment with 'bodies: []' and 'joints: []' is what loads in "
                                f"both modes; got bodies={env.get('bodies')!r}, joints={env.get('joints')!r} "
                                f"[{EMPTY_ENV_LOADS}]")
    if "enclosure" in world:
        _vector(problems, f"{world_path}: enclosure", world["enclosure"], ("length", "width", "height"), WORLD_VALUES)
    if "gravity" in world:
        _vector(problems, f"{world_path}: gravity", world["gravity"], "xyz", WORLD_VALUES)
    if "max iterations" in world:
        _number(problems, f"{world_path}: max iterations", world["max iterations"], WORLD_VALUES,
                integer=True, lo=0, hi=2**32 - 1)
    for ident in _identifiers(problems, world_path, world, "lights"):
        _check_light(problems, world_path, ident, world[ident] or {})
    for ident in _identifiers(problems, world_path, world, "cameras"):
        _check_camera(problems, world_path, ident, world[ident] or {})
    return problems


# --------------------------------------------------------------------------- tests
def test_the_sample_scene_has_every_key_ambf_needs():
    assert scene_problems(ADF / "launch.yaml") == []


def test_the_world_names_an_empty_environment_beside_it():
    world = yaml.safe_load((ADF / "world.yaml").read_text())
    env = yaml.safe_load((ADF / world["environment"]).read_text())
    assert env["bodies"] == [] and env["joints"] == []
    assert "enclosure" not in world


@pytest.fixture
def scene(tmp_path):
    """A copy of launch_config/adf/ to break; returns (folder, edit) where edit(file, fn) rewrites
    the YAML document of ``file`` with ``fn(doc)``."""
    folder = tmp_path / "adf"
    shutil.copytree(ADF, folder)

    def edit(name, fn):
        doc = yaml.safe_load((folder / name).read_text())
        fn(doc)
        (folder / name).write_text(yaml.safe_dump(doc, sort_keys=False))
    return folder, edit


def _drop(key):
    return lambda d: d.pop(key)


@pytest.mark.parametrize("name, fn, expect", [
    ("world.yaml", _drop("environment"), ("missing key 'environment'", "afFramework.cpp ~5670")),
    ("world.yaml", lambda d: (d.pop("environment"), d.update(enclosure={"length": 2.0, "width": 2.0, "height": 2.0})),
     ("'enclosure' without 'environment'", "createDefaultWorld")),
    ("world.yaml", lambda d: d.update(environment="tracked_bodies.yaml"), ("created twice", "resolvePath")),
    ("world.yaml", lambda d: d.update(environment="nowhere.yaml"), ("no file", "resolvePath")),
    ("empty_environment.yaml", lambda d: d.update(bodies=["BODY x"], **{"BODY x": {"name": "x"}}),
     ("bodies: []", "observed")),
    ("world.yaml", lambda d: d["microscope_left"]["look at"].pop("y"), ("microscope_left.look at: missing key 'y'",
                                                                        "positionFromNode")),
    ("world.yaml", lambda d: d["microscope_right"]["clipping plane"].pop("far"), ("missing key 'far'",
                                                                                  "loadCameraAttribs")),
    ("world.yaml", lambda d: d["light_top"].update({"shadow quality": 7}), ("shadow quality", "loadLightAttribs")),
    ("world.yaml", lambda d: d["cameras"].append("nocam"), ("'nocam', which is not a key", "node[identifier]")),
    ("launch.yaml", _drop("color config"), ("missing key 'color config'", "loadLaunchFileAttribs")),
    ("launch.yaml", _drop("input devices config"), ("missing key 'input devices config'", "loadLaunchFileAttribs")),
    ("tracked_bodies.yaml", lambda d: d["BODY drill"].pop("mass"), ("BODY drill: missing key 'mass'",
                                                                    "getInertialAttrisFromNode")),
    ("tracked_bodies.yaml", lambda d: d["BODY phantom"].update(mass=1.0), ("must be mass 0", "sags")),
    ("tracked_bodies.yaml", lambda d: d["BODY phantom"]["geometry"].pop("z"), ("shape geometry: missing key 'z'",
                                                                               "copyPrimitiveShapeData")),
    ("tracked_bodies.yaml", lambda d: d["BODY drill"]["compound shape"][1].pop("offset"),
     ("compound shape[1]: missing key 'offset'", "getVisualAttribsFromNode")),
    ("tracked_bodies.yaml", lambda d: d["BODY pointer"]["location"]["orientation"].pop("r"),
     ("orientation: missing key 'r'", "rotationFromNode")),
])
def test_each_broken_rule_is_reported_with_its_source(scene, name, fn, expect):
    folder, edit = scene
    edit(name, fn)
    problems = scene_problems(folder / "launch.yaml")
    assert len(problems) == 1, problems
    for text in expect:
        assert text in problems[0], problems[0]


def test_a_comment_only_environment_is_refused(scene):
    folder, _ = scene
    (folder / "empty_environment.yaml").write_text("# nothing here\n")
    problems = scene_problems(folder / "launch.yaml")
    assert len(problems) == 1 and "empty (null)" in problems[0] and "loadModelAttribs" in problems[0], problems
