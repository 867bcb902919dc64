"""Where calibration images come from: a folder of image files, a list of arrays, or a ROS 1 bag.

Stereo pairing rule for two folders (:func:`pair_stereo_folders`): in each folder, when some
image names contain the side word (``left`` in the left folder, ``right`` in the right one,
any case), only those images are that side's, and an image's *key* is its file stem with the
first occurrence of the side word removed (``left01.jpg`` → ``01``, ``cam_left_0007.png`` →
``cam__0007``); otherwise every image of the folder is used and the key is the stem
(``000123.png`` ↔ ``000123.png``). Images whose keys are equal form a pair; the others are
reported as unmatched. The two folders may be the same folder (``left*.png`` and
``right*.png`` side by side).

Stereo pairing for a bag (:func:`stereo_views_from_bag`): each left image is paired with the
right image of the nearest header stamp when they differ by at most ``max_dt`` seconds, one to
one, in time order.
"""

import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..errors import CameraError
from ..io.image import IMAGE_SUFFIXES, read_image


@dataclass
class View:
    """One calibration image: ``name`` (unique, used for reports and overlays) and either a
    ``path`` to read or an ``image`` already in memory (uint8/uint16, gray, BGR or BGRA).
    ``stamp``: header time in seconds (bag input) or None."""

    name: str
    path: Path = None
    image: np.ndarray = None
    stamp: float = None

    def load_gray(self):
        """The view as an 8-bit gray image (H, W); raises FileFormatError naming the file when it
        cannot be read (:func:`pipelines.io.image.read_image`), CameraError for an image in memory
        that is not one."""
        import cv2
        img = self.image
        if img is None:
            if self.path is None:
                raise CameraError(f"{self.name}: neither a path nor an image")
            img = read_image(self.path, "gray")
        img = np.asarray(img)
        if img.dtype == np.uint16:
            img = (img >> 8).astype(np.uint8)
        elif img.dtype != np.uint8:
            raise CameraError(f"{self.name}: expected an 8- or 16-bit image, got {img.dtype}")
        if img.ndim == 3 and img.shape[2] in (3, 4):
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
        if img.ndim != 2 or min(img.shape) < 8:
            raise CameraError(f"{self.name}: expected a gray or colour image, got shape {img.shape}")
        return img


@dataclass
class StereoViews:
    """Paired stereo views: ``left`` and ``right`` (same length, pair i = left[i], right[i]);
    ``unmatched_left`` / ``unmatched_right``: names that found no partner."""

    left: list
    right: list
    unmatched_left: list = field(default_factory=list)
    unmatched_right: list = field(default_factory=list)

    def __len__(self):
        return len(self.left)


def _natural_key(text):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", text)]


def list_images(folder):
    """Image files of ``folder`` (suffixes in :data:`IMAGE_SUFFIXES`), in natural order
    (``img2`` before ``img10``). Raises CameraError when the folder is missing or holds none."""
    folder = Path(folder)
    if not folder.is_dir():
        raise CameraError(f"{folder}: not a folder of images")
    files = sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES),
                   key=lambda p: _natural_key(p.name))
    if not files:
        raise CameraError(f"{folder}: no image files ({', '.join(IMAGE_SUFFIXES)})")
    return files


def views_from_folder(folder):
    """One :class:`View` per image file of ``folder`` (see :func:`list_images`), named by file name."""
    return [View(name=p.name, path=p) for p in list_images(folder)]


def views_from_arrays(images, prefix="view"):
    """Views of in-memory images (a sequence of arrays), named ``{prefix}000``, ``{prefix}001``…"""
    return [View(name=f"{prefix}{i:03d}", image=np.asarray(img)) for i, img in enumerate(images)]


def _side_keys(files, side):
    """key → path for one side of a stereo folder pair (see the module docstring)."""
    pattern = re.compile(side, re.IGNORECASE)
    tagged = [p for p in files if pattern.search(p.stem)]
    chosen = tagged if tagged else files
    keys = {}
    for p in chosen:
        key = pattern.sub("", p.stem, count=1) if tagged else p.stem
        if key in keys:
            raise CameraError(f"{p.parent}: {keys[key].name} and {p.name} have the same pair key {key!r}")
        keys[key] = p
    return keys


def pair_stereo_folders(left_dir, right_dir):
    """Pair the images of two folders by name (rule in the module docstring).

    Returns :class:`StereoViews` in the natural order of the keys; names without a partner go
    to ``unmatched_left`` / ``unmatched_right``. Raises CameraError when no pair matches.
    """
    left = _side_keys(list_images(left_dir), "left")
    right = _side_keys(list_images(right_dir), "right")
    common = sorted(set(left) & set(right), key=_natural_key)
    if not common:
        raise CameraError(f"no left/right pairs: {len(left)} images in {left_dir} and {len(right)} in {right_dir} "
                          f"share no name key (e.g. left {next(iter(left))!r}, right {next(iter(right))!r}); "
                          "pairs are matched by the file name with 'left'/'right' removed")
    return StereoViews(
        left=[View(name=left[k].name, path=left[k]) for k in common],
        right=[View(name=right[k].name, path=right[k]) for k in common],
        unmatched_left=sorted((left[k].name for k in set(left) - set(right)), key=_natural_key),
        unmatched_right=sorted((right[k].name for k in set(right) - set(left)), key=_natural_key))


def _bag_image_topic(bag, topic):
    """The image topic to read: ``topic`` itself, or the bag's only image topic when None."""
    from ..bag import IMAGE_TYPES, bag_topics
    if topic is not None:
        return topic
    image_topics = [t for t, info in bag_topics(bag).items() if info.msgtype in IMAGE_TYPES]
    if len(image_topics) != 1:
        raise CameraError(f"{bag}: {len(image_topics)} image topics ({', '.join(image_topics) or 'none'}); "
                          "name one with --topic")
    return image_topics[0]


def views_from_bag(bag, topic=None, step=1):
    """One :class:`View` per message of an image topic (sensor_msgs/Image or CompressedImage)
    of a ROS 1 bag, every ``step``-th message, named ``{topic}@{stamp:.6f}``; ``topic`` may be
    None when the bag holds a single image topic."""
    from ..bag import iter_images
    topic = _bag_image_topic(bag, topic)
    views = [View(name=f"{topic.strip('/').replace('/', '_')}@{m.t:.6f}", image=m.image, stamp=m.t)
             for m in iter_images(bag, topic, step=step)]
    if not views:
        raise CameraError(f"{bag}: topic {topic} holds no images")
    return views


def stereo_views_from_bag(bag, left_topic, right_topic, max_dt=0.005, step=1):
    """Stereo views from two image topics of a bag, paired by header stamp (nearest, within
    ``max_dt`` seconds, one to one). Unpaired messages are reported by name."""
    if not left_topic or not right_topic:
        raise CameraError("a stereo bag needs both --left-topic and --right-topic")
    left = views_from_bag(bag, left_topic, step=step)
    right = views_from_bag(bag, right_topic, step=step)
    from ..sync.streams import match_stamps
    pairs = match_stamps([v.stamp for v in left], [v.stamp for v in right], max_dt)
    if len(pairs) == 0:
        raise CameraError(f"{bag}: no {left_topic} / {right_topic} messages within {max_dt * 1e3:g} ms of each other")
    il, ir = set(pairs[:, 0]), set(pairs[:, 1])
    return StereoViews(left=[left[i] for i in pairs[:, 0]], right=[right[j] for j in pairs[:, 1]],
                       unmatched_left=[v.name for i, v in enumerate(left) if i not in il],
                       unmatched_right=[v.name for j, v in enumerate(right) if j not in ir])


def is_bag(source):
    """True when ``source`` names a ROS 1 bag file (a ``.bag`` path)."""
    return isinstance(source, (str, Path)) and Path(source).suffix == ".bag"


def check_step(step):
    """``step`` as an int if it is a whole number ≥ 1 (use every step-th image), else CameraError."""
    if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 1:
        raise CameraError(f"step: expected a whole number ≥ 1 (use every step-th image), got {step!r}")
    return int(step)


def resolve_views(source, topic=None, step=1):
    """Views of a mono source: a folder, a ``.bag`` file (with ``topic``), a sequence of image
    paths, a sequence of arrays, or a list of :class:`View`; every ``step``-th one (the first,
    the (1 + step)-th, …) whatever the source."""
    step = check_step(step)
    if isinstance(source, (str, Path)):
        return views_from_bag(source, topic, step) if is_bag(source) else views_from_folder(source)[::step]
    items = list(source)
    if not items:
        raise CameraError("no images given")
    if all(isinstance(v, View) for v in items):
        return items[::step]
    if all(isinstance(v, (str, Path)) for v in items):
        return [View(name=Path(p).name, path=Path(p)) for p in items][::step]
    if all(isinstance(v, np.ndarray) for v in items):
        return views_from_arrays(items)[::step]
    raise CameraError("images must be a folder, a .bag file, image paths, arrays or Views")


def resolve_stereo_views(left, right=None, left_topic=None, right_topic=None, max_dt=0.005, step=1):
    """Stereo views: two folders, one ``.bag`` (with both topics), or two equal-length
    sequences (arrays, paths or Views) paired by index; every ``step``-th pair (of the bag's
    messages: every step-th message of each topic)."""
    step = check_step(step)
    if is_bag(left):
        if right is not None and not is_bag(right):
            raise CameraError(f"a stereo bag is one file with two topics; got a second source {right}")
        return stereo_views_from_bag(left, left_topic, right_topic, max_dt=max_dt, step=step)
    if right is None:
        raise CameraError("stereo calibration needs a left and a right source (two folders or one bag)")
    if isinstance(left, (str, Path)) and isinstance(right, (str, Path)):
        pairs = pair_stereo_folders(left, right)
        return replace(pairs, left=pairs.left[::step], right=pairs.right[::step])
    lv, rv = resolve_views(left), resolve_views(right)
    if len(lv) != len(rv):
        raise CameraError(f"{len(lv)} left and {len(rv)} right images: sequences are paired by index "
                          "and must have the same length")
    for side, views in (("left", lv), ("right", rv)):
        for v in views:
            if v.path is None and not v.name.startswith(side):
                v.name = f"{side}_{v.name}"
    return StereoViews(left=lv[::step], right=rv[::step])
