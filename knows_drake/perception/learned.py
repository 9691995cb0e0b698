"""A learned segmenter: object masks from the RGB image alone, named through the task's BDDL.

The network (knows_drake.perception.segmenter_net) labels every pixel with one of
`SEGMENTER_CLASSES`: the LIBERO object classes of the 16 SafeLIBERO tasks and the benchmark's
obstacles and pedestals, where classes that look the same share one class (the benchmark's
milk-carton obstacle is LIBERO's milk scaled, its red mug LIBERO's red mug, and so on:
`segmenter_class`). Instances come from the class image and the task's objects:

- a class none of the task's objects has is dropped (the BDDL says it is not there), and so
  are the objects the episode parks out of the workspace (`absent`: the level's set-up says
  which obstacles it does not use);
- pixels the network is unsure of (top class probability below `min_confidence`) are none;
- a class one object has: its largest connected component, and those others of at least
  `min_pixels` that lie within `join_distance` of it (back-projected; without depth and pose:
  those of a `keep_fraction` of its size), are that object's mask;
- a class several objects have (the two black bowls of the spatial tasks, a milk carton beside
  a milk-carton obstacle): one component per object. With depth and the camera's pose (the
  EllipsoidTracker hands the CameraInfo to a segmenter with `uses_camera_info`) the
  components' world positions are matched to the objects' BDDL placement regions
  (`placement_priors`: what the task says, not where the objects are; an object on another
  object has that one's region) at minimum total distance; an object whose region is a parking
  place (an obstacle not in use, which a level may bring in) or that has none takes only a
  component no object within UNPLACED_COST of its region explains; without depth, components
  are named left to right.
  Further components join the nearest named one, or are dropped if far. A swap the naming
  makes later on (objects carried away from their regions) is the tracker's to undo: it
  re-associates labels by colour and distance.

The segmenter is stateless: the same image gives the same masks, so a Drake system may call it
as often as it likes. Weights load offline from a file (`DEFAULT_WEIGHTS`, shipped with the
package, with its provenance in the JSON beside it).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Collection, Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np

from knows_drake.perception.masks import ObjectMasks

SEGMENTER_CLASSES = (
    "background",
    "akita_black_bowl",
    "alphabet_soup",
    "basket",
    "bbq_sauce",
    "butter",
    "chocolate_pudding",
    "cookies",
    "cream_cheese",
    "glazed_rim_porcelain_ramekin",
    "ketchup",
    "milk",
    "moka_pot",
    "orange_juice",
    "pedestal",
    "plate",
    "porcelain_mug",
    "red_coffee_mug",
    "salad_dressing",
    "tomato_sauce",
    "white_storage_box",
    "white_yellow_mug",
    "wine_bottle",
    "yellow_book",
)
"""The network's classes; index 0 is everything that is no movable object (table, robot,
fixtures)."""

_SAME_LOOK = {
    "kd_milk_obstacle": "milk",
    "kd_milk_small_obstacle": "milk",
    "kd_moka_pot_obstacle": "moka_pot",
    "kd_moka_pot_small_obstacle": "moka_pot",
    "kd_red_coffee_mug_obstacle": "red_coffee_mug",
    "kd_white_storage_box_obstacle": "white_storage_box",
    "kd_wine_bottle_obstacle": "wine_bottle",
    "kd_wine_bottle_small_obstacle": "wine_bottle",
    "kd_yellow_book_obstacle": "yellow_book",
    "kd_box_base": "pedestal",
    "kd_box_small_base": "pedestal",
    # the original SafeLIBERO release's obstacle classes
    "moka_pot_obstacle": "moka_pot",
    "white_storage_box_obstacle": "white_storage_box",
    "milk_obstacle": "milk",
    "wine_bottle_obstacle": "wine_bottle",
    "red_coffee_mug_obstacle": "red_coffee_mug",
    "yellow_book_obstacle": "yellow_book",
    "box_base": "pedestal",
    "box_small_base": "pedestal",
    "moka_pot": "moka_pot",
    "white_storage_box": "white_storage_box",
    "yellow_book": "yellow_book",
}

DEFAULT_WEIGHTS = Path(__file__).with_name("weights") / "segmenter.pt"
WORKSPACE_RADIUS = 2.0  # m about the world origin: placement regions farther off are parking
# What naming a component after an object without a region in the workspace (a parked obstacle,
# which a level may bring in) costs, in metres of distance from a region: an object within this
# of its own region keeps the component, so a parked obstacle of the same look takes only a
# component that none of them explains.
UNPLACED_COST = 0.3


def segmenter_class(category: str) -> str | None:
    """The network class of a LIBERO object category (BDDL type), None if it has none."""
    category = str(category).lower()
    if category in SEGMENTER_CLASSES[1:]:
        return category
    return _SAME_LOOK.get(category)


def provenance_path(weights: str | Path) -> Path:
    return Path(weights).with_suffix(".json")


def load_network(weights: str | Path = DEFAULT_WEIGHTS, device: str = "cpu"):
    """(network in eval mode, its saved config) from a weights file, offline."""
    from knows_drake.perception.segmenter_net import load_saved_network

    weights = Path(weights)
    if not weights.is_file():
        raise FileNotFoundError(f"segmenter weights {weights} do not exist")
    network, config = load_saved_network(weights, device)
    classes = tuple(config["classes"])
    if classes != SEGMENTER_CLASSES:
        raise ValueError(
            f"{weights} was trained for classes {classes}, this code has {SEGMENTER_CLASSES}"
        )
    return network, config


def placement_priors(env) -> dict[str, tuple[float, float]]:
    """Object name -> the centre (x, y) of its BDDL placement region in the world: for the objects
    that LIBERO places on a table region, its placement samplers' ranges about their reference
    position; for an object the BDDL places on or in another (a bowl on a ramekin, a bowl on a
    cabinet's top region), the centre of what it stands on. Objects without either are left
    out."""
    initializer = getattr(env, "placement_initializer", None)
    samplers = getattr(initializer, "samplers", {}) or {}
    priors = {}
    for name, sampler in samplers.items():
        x_ranges, y_ranges = getattr(sampler, "x_ranges", None), getattr(sampler, "y_ranges", None)
        reference = getattr(sampler, "reference_pos", None)
        if x_ranges is None or y_ranges is None or reference is None or not len(x_ranges):
            continue
        x = float(np.mean([np.mean(r) for r in x_ranges])) + float(reference[0])
        y = float(np.mean([np.mean(r) for r in y_ranges])) + float(reference[1])
        priors[str(name).removesuffix("_sampler")] = (x, y)  # fixtures' samplers: "<name>_sampler"
    problem = getattr(env, "parsed_problem", None) or {}
    supports = {
        str(fact[1]): str(fact[2])
        for fact in problem.get("initial_state", ())
        if len(fact) == 3 and str(fact[0]).lower() in ("on", "in") and str(fact[1]) not in priors
    }
    changed = True
    while changed:  # along chains of objects standing on objects
        changed = False
        for name, support in supports.items():
            if name in priors:
                continue
            owner = _owner(support, priors)
            if owner is not None:
                priors[name] = priors[owner]
                changed = True
    return priors


def _owner(support: str, placed) -> str | None:
    """What `support` belongs to among the `placed` names: itself, or the fixture or object
    whose region it is ("<name>_<region>", the longest such name), None if neither."""
    if support in placed:
        return support
    owners = [name for name in placed if support.startswith(name + "_")]
    return max(owners, key=len, default=None)


def scene_object_categories(env) -> dict[str, str]:
    """Object name -> BDDL category of a LIBERO env's movable objects, from its parsed BDDL."""
    categories = {}
    for category, names in env.parsed_problem["objects"].items():
        for name in names:
            categories[str(name)] = str(category)
    return {name: categories[name] for name in env.objects_dict}


EDGE_PX = 2  # how deep into a mask its edge reaches, for depth_edge_m [pixels]
SUPPORT_RING_PX = 3  # how far around a mask the surface it stands on is looked for [pixels]


class LearnedSegmenter:
    """Segmenter from RGB (and depth, for naming same-looking objects): see the module
    docstring.

    Args:
        objects: the task's movable objects, name -> BDDL category, in label order (e.g.
            `scene_object_categories(scene.env.env)`); objects without a network class get
            empty masks.
        weights: the weights file (default: the shipped one).
        priors: object name -> (x, y) of its BDDL placement region (`placement_priors`), to
            name same-looking objects; without, left to right.
        device: torch device of the network; None: the GPU where there is one, as the policies
            load (the masks differ only by float rounding).
        min_pixels: smaller components are noise.
        min_confidence: pixels whose top class probability is lower are no object.
        keep_fraction: without depth and pose, an object's components smaller than this
            fraction of its largest are dropped (stray pixels elsewhere spoil the fit).
        join_distance: m: a further component of a class joins the nearest named one within
            this distance (without depth and pose: 10 pixels), else it is dropped.
        seed_fraction: of a class several objects have, a component smaller than this
            fraction of the class's largest names no object by itself (it may join one).
        erode_px: masks are eroded by this many pixels (their edges are the least sure).
        depth_edge_m: with depth, a mask's edge pixels more than this nearer or farther than
            the mask's inner pixels around them are dropped: edges that bleed onto the
            background behind an object (or an occluder before it) would pull the fit there.
            None: kept.
        support_band_m: with depth and the camera's pose, a mask's pixels less than this high
            above the surface its object stands on (the median height of the unlabelled pixels
            around the mask that lie lower than the mask's median) are dropped: the mask's edges
            bleed onto the table, and one such point beside a flat object (a plate) tilts and
            shifts its whole minimum-volume fit. None: kept.
    """

    inputs = frozenset({"rgb", "depth"})
    uses_camera_info = True
    uses_absent_objects = True  # the EllipsoidTracker hands it the episode's parked objects

    def __init__(
        self,
        objects: Mapping[str, str],
        *,
        weights: str | Path = DEFAULT_WEIGHTS,
        priors: Mapping[str, Sequence[float]] | None = None,
        device: str | None = None,
        min_pixels: int = 10,
        min_confidence: float = 0.7,
        keep_fraction: float = 0.2,
        join_distance: float = 0.08,
        seed_fraction: float = 0.05,
        erode_px: int = 0,
        depth_edge_m: float | None = 0.03,
        support_band_m: float | None = 0.003,
    ):
        import torch  # lazy: seconds to import

        self._torch = torch
        device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        self._labels = tuple(objects)
        self._network, self.config = load_network(weights, device)
        self._device = device
        self.weights = Path(weights)
        self.name = learned_segmenter_name(weights)
        self._min_pixels = int(min_pixels)
        self._min_confidence = float(min_confidence)
        self._keep_fraction = float(keep_fraction)
        self._join_distance = float(join_distance)
        self._seed_fraction = float(seed_fraction)
        self._erosion = (
            cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * erode_px + 1,) * 2)
            if erode_px > 0
            else None
        )
        self._depth_edge_m = None if depth_edge_m is None else float(depth_edge_m)
        self._support_band_m = None if support_band_m is None else float(support_band_m)
        self._priors = {k: np.asarray(v, dtype=float)[:2] for k, v in (priors or {}).items()}
        self._names_of_class: dict[int, list[int]] = {}
        for index, name in enumerate(self._labels):
            visual = segmenter_class(objects[name])
            if visual is not None:
                self._names_of_class.setdefault(SEGMENTER_CLASSES.index(visual), []).append(index)
        if any(len(names) > 1 for names in self._names_of_class.values()):
            import scipy.optimize  # noqa: F401 - imported now, not at the first tick (~0.8 s)
        self.classify(np.zeros((64, 64, 3), dtype=np.uint8))  # warm-up: the first call is slow

    @classmethod
    def for_scene(cls, scene, **kwargs) -> LearnedSegmenter:
        """The segmenter of a LiberoScene's task: its movable objects (label order as the
        simulator segmenter's) and their placement regions."""
        env = scene.env.env
        categories = scene_object_categories(env)
        objects = {name: categories[name] for name in scene.movable_object_names}
        kwargs.setdefault("priors", placement_priors(env))
        return cls(objects, **kwargs)

    @property
    def labels(self) -> tuple[str, ...]:
        return self._labels

    def classify(self, rgb: np.ndarray) -> np.ndarray:
        """(H, W) int class index per pixel (into SEGMENTER_CLASSES)."""
        return self.classify_batch(np.asarray(rgb)[None])[0]

    def classify_batch(self, rgb: np.ndarray) -> np.ndarray:
        """(B, H, W, 3) uint8 -> (B, H, W) int class indices."""
        from knows_drake.perception.segmenter_net import rgb_to_tensor

        rgb = np.ascontiguousarray(rgb)
        if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be (B, H, W, 3) uint8, got {rgb.dtype} {rgb.shape}")
        with self._torch.inference_mode():
            logits = self._network(rgb_to_tensor(rgb, self._device))
            probability, classes = logits.float().softmax(dim=1).max(dim=1)
            classes[probability < self._min_confidence] = 0
            return classes.to(self._torch.int32).cpu().numpy()

    def segment(
        self,
        camera: str,
        *,
        rgb: np.ndarray,
        depth: np.ndarray | None = None,
        camera_info=None,
        absent: Collection[str] = (),
        **_,
    ) -> ObjectMasks:
        """The task's object masks in one camera's image; `absent`: objects the episode keeps
        out of the workspace (EpisodeScenario.parked_objects), which get no mask."""
        return self.masks_from_classes(
            self.classify(rgb), depth=depth, camera_info=camera_info, absent=absent
        )

    # ------------------------------------------------------------------ instances

    def masks_from_classes(
        self, classes: np.ndarray, *, depth=None, camera_info=None, absent: Collection[str] = ()
    ):
        """ObjectMasks of the task's objects from a class image (see the module docstring)."""
        label_image = np.full(classes.shape, -1, dtype=np.int32)
        # Every pixel's world point, once per image (NaN without depth): naming and the support
        # band both read it.
        world = None
        if depth is not None and camera_info is not None:
            world = _world_points(np.asarray(depth), camera_info)
        present = np.unique(classes)
        absent = {self._labels.index(name) for name in absent if name in self._labels}
        for class_index in present[present > 0]:
            names = [n for n in self._names_of_class.get(int(class_index), ()) if n not in absent]
            if not names:
                continue
            count, components, stats, centroids = cv2.connectedComponentsWithStats(
                (classes == class_index).astype(np.uint8), connectivity=8
            )
            areas = stats[:, cv2.CC_STAT_AREA].copy()
            areas[0] = 0  # component 0 is the rest of the image
            order = [int(c) for c in np.argsort(-areas) if areas[c] >= self._min_pixels]
            if not order:
                continue
            lookup = np.full(count, -1, dtype=np.int32)  # component -> label index
            places, metric = self._positions(components, count, centroids, world)
            if len(names) == 1 and not metric:
                keep = [c for c in order if areas[c] >= self._keep_fraction * areas[order[0]]]
                lookup[keep] = names[0]
            else:
                seeds = [c for c in order if areas[c] >= self._seed_fraction * areas[order[0]]]
                named = self._name_components(names, seeds, places, metric, areas)
                for component, name in named.items():
                    lookup[component] = name
                limit = self._join_distance if metric else 10.0
                for component in order:
                    if component in named or component not in places or not named:
                        continue
                    nearest = min(
                        named, key=lambda s: np.linalg.norm(places[component] - places[s])
                    )
                    if np.linalg.norm(places[component] - places[nearest]) <= limit:
                        lookup[component] = named[nearest]
            chosen = lookup[components]
            label_image = np.where(chosen >= 0, chosen, label_image)
        if self._depth_edge_m is not None and depth is not None:
            label_image = self._trim_depth_edges(label_image, np.asarray(depth, dtype=np.float32))
        if self._support_band_m is not None and world is not None:
            label_image = self._trim_support(label_image, world[..., 2])
        if self._erosion is not None:  # boundary pixels are the least sure
            for label in np.unique(label_image[label_image >= 0]):
                mask = (label_image == label).astype(np.uint8)
                label_image[(mask > 0) & (cv2.erode(mask, self._erosion) == 0)] = -1
        return ObjectMasks(self._labels, label_image)

    def _trim_depth_edges(self, label_image: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Each mask without its edge pixels (within EDGE_PX of its outside) whose depth lies
        more than depth_edge_m outside the range of its inner pixels within EDGE_PX + 1."""
        inner_kernel = np.ones((2 * EDGE_PX + 1,) * 2, np.uint8)
        near_kernel = np.ones((2 * EDGE_PX + 3,) * 2, np.uint8)
        finite = np.isfinite(depth)
        for label in np.unique(label_image[label_image >= 0]):
            mask = (label_image == label).astype(np.uint8)
            inner = (cv2.erode(mask, inner_kernel) > 0) & finite
            if not inner.any():
                continue  # too thin to tell its edge from its inside
            far = cv2.dilate(np.where(inner, depth, -np.inf).astype(np.float32), near_kernel)
            near = cv2.erode(np.where(inner, depth, np.inf).astype(np.float32), near_kernel)
            edge = (mask > 0) & ~inner & np.isfinite(far)
            with np.errstate(invalid="ignore"):
                off = (depth > far + self._depth_edge_m) | (depth < near - self._depth_edge_m)
            label_image[edge & (off | ~finite)] = -1
        return label_image

    def _trim_support(self, label_image: np.ndarray, height: np.ndarray) -> np.ndarray:
        """Each mask without its pixels within support_band_m above the surface it stands on
        (see the class docstring); a mask that would lose half its pixels or more is kept whole
        (its object lies on its side, or the surface is not what surrounds it). `height`: each
        pixel's world z, NaN where it has no depth."""
        valid = np.isfinite(height)
        ring_kernel = np.ones((2 * SUPPORT_RING_PX + 1,) * 2, np.uint8)
        unlabelled = (label_image < 0) & valid
        for label in np.unique(label_image[label_image >= 0]):
            mask = label_image == label
            inside = height[mask & valid]
            ring = height[(cv2.dilate(mask.astype(np.uint8), ring_kernel) > 0) & unlabelled]
            if len(inside) == 0 or len(ring) == 0:
                continue
            below = ring[ring < np.median(inside)]
            if len(below) < 5:
                continue  # nothing around it lower than itself: no surface seen
            band = mask & valid & (height < np.median(below) + self._support_band_m)
            if band.sum() < 0.5 * mask.sum():
                label_image[band] = -1
        return label_image

    def _positions(self, components, count, centroids, world):
        """Per component: its mean world position (True: metric) where it has valid depth,
        else its image centroid (False), for every component at once. `world`: each pixel's
        world point (NaN where it has no depth), or None."""
        if world is not None:
            v, u = np.nonzero(components > 0)
            points = world[v, u]
            valid = np.isfinite(points[:, 0])
            ids, points = components[v[valid], u[valid]], points[valid]
            counts = np.bincount(ids, minlength=count)
            if np.all(counts[1:] > 0):
                sums = np.stack([np.bincount(ids, points[:, k], count) for k in range(3)], 1)
                means = sums / np.maximum(counts, 1)[:, None]
                return {c: means[c] for c in range(1, count)}, True
        return {c: np.asarray(centroids[c], dtype=float) for c in range(1, count)}, False

    def _name_components(self, names, seeds, places, metric, areas) -> dict[int, int]:
        """component -> label index for a class's candidate components (`seeds`, largest
        first). With positions and regions: the minimum total cost, where naming a component
        after an object costs its distance (m) from the object's region, or, for an object
        without a region in the workspace (a parked obstacle, or none given), UNPLACED_COST plus
        up to 0.1 for smaller components; objects left over get none. Without: left to right,
        one component per object, largest first."""
        if metric:
            from scipy.optimize import linear_sum_assignment  # lazy: ~0.8 s

            largest = float(areas[seeds[0]])
            cost = np.empty((len(seeds), len(names)))
            for column, n in enumerate(names):
                prior = self._priors.get(self._labels[n])
                for row, s in enumerate(seeds):
                    if prior is not None and np.linalg.norm(prior) < WORKSPACE_RADIUS:
                        cost[row, column] = np.linalg.norm(places[s][:2] - prior)
                    else:
                        cost[row, column] = UNPLACED_COST + 0.1 * (1.0 - areas[s] / largest)
            rows, columns = linear_sum_assignment(cost)
            return {seeds[r]: names[c] for r, c in zip(rows, columns, strict=True)}
        seeds = seeds[: len(names)]
        ranked = sorted(seeds, key=lambda s: places[s][0])
        return {s: n for s, n in zip(ranked, names, strict=False)}


def _world_points(depth: np.ndarray, camera_info) -> np.ndarray:
    """(H, W, 3) world point of each pixel of a depth image, NaN where its depth is not valid."""
    valid = np.isfinite(depth) & (depth > camera_info.near) & (depth < camera_info.far)
    v, u = np.nonzero(valid)
    world = np.full((*depth.shape, 3), np.nan)
    world[v, u] = camera_info.back_project(u, v, depth[v, u].astype(float))
    return world


def learned_segmenter_name(weights: str | Path = DEFAULT_WEIGHTS) -> str:
    """The name result rows record: learned, a colon and the weights' sha256 (12 hex digits)."""
    return "learned:" + hashlib.sha256(Path(weights).read_bytes()).hexdigest()[:12]


SEGMENTERS = ("simulator", "learned")


def segmenter_setting(kind: str, weights: str | Path | None = None) -> str:
    """The name rows record for the run command's --segmenter `kind`."""
    if kind == "simulator":
        return "simulator"
    if kind == "learned":
        return learned_segmenter_name(weights or DEFAULT_WEIGHTS)
    raise ValueError(f"unknown segmenter {kind!r}; choose one of {', '.join(SEGMENTERS)}")


def read_provenance(weights: str | Path = DEFAULT_WEIGHTS) -> dict:
    """The JSON beside a weights file (what it was trained on, how, and its measured numbers)."""
    return json.loads(provenance_path(weights).read_text())
