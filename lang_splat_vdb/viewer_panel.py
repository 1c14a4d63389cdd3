"""The language panel of the nerfstudio viewer: type a query, watch the matching Gaussians
light up, read off where the objects are, export one as a PLY.

How it reaches the viewer (nerfstudio 1.1.5, viser 0.2.7). nerfstudio installs every
``ViewerElement`` attribute of the model under "Custom Elements" and hands every
``ViewerControl`` attribute the running viewer. ``LangSplatVDBModel`` carries one of each:
:class:`LanguagePanel` (a ViewerElement whose ``install`` adds the whole panel with viser's
own GUI calls, so that the controls come in this order rather than in nerfstudio's
alphabetical one) and a ViewerControl, through which the panel finds the run folder (the
viewer's log file sits in it), the dataparser transform and the viser server.

The controls, top to bottom: Query (text; a query runs 0.4 s after the last keystroke, or at
once with Search), Threshold (cosine, slider), Limit (most Gaussians per phrase, 0 = none),
Highlight colour, Recolour (on/off), Boxes and labels (on/off), Clear, the results (one line
per object: label, Gaussians, score, centroid and size in the capture frame), and Export:
an object chooser and a button that writes that object's Gaussians as a 3DGS PLY into
``<run>/exports/`` and sends the file to the browser.

Live recolouring. A query leaves a :class:`Highlight` (a mask over the model's Gaussians and a
colour) in ``model.highlight``; the model's ``get_outputs`` (outside training) passes the
masked Gaussians' colours through :func:`recolour` inside its rasterization call, and the
panel asks the viewer to render again. Nothing is reloaded, nothing restarts, the model's
parameters are never touched; clearing sets ``model.highlight = None``.

Where the embeddings come from (:func:`open_model_scene`): the store the model embedded into
in this process (``model.store``, left open by ``ns-train``'s embedding), else the run's
store on disk (``ns-viewer`` on a finished run), opened when its provenance names the
Gaussians the viewer shows. Coordinates are in the capture frame (transforms.json's, see
:mod:`lang_splat_vdb.scene`); the viewer draws nerfstudio's training frame scaled by
``VISER_NERFSTUDIO_SCALE_RATIO`` (10), so boxes and labels are mapped capture -> training
-> x10.

Every failure (no store yet, another run's store, a bad threshold or limit, an export with
nothing matched) is a line in the panel; the viewer keeps running.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import re
import threading
import time
import traceback
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch
from nerfstudio.viewer.viewer import VISER_NERFSTUDIO_SCALE_RATIO
from nerfstudio.viewer.viewer_elements import ViewerControl, ViewerElement
from torch import Tensor

from lang_splat_vdb.gaussians import rgb_to_sh_dc

DEFAULT_HIGHLIGHT_RGB = (255, 0, 255)
"""Magenta: rare in captured scenes, so the matches stand out."""
BOX_RGB = (255, 211, 105)
"""Boxes and labels in nerfstudio's brand yellow, distinct from the highlight."""
DEBOUNCE_S = 0.4
"""A typed query runs this long after the last keystroke (each keystroke sends an update)."""
MAX_LISTED = 12
"""Objects listed in the panel (and offered for export), best first."""
SCENE_NODE = "/language_query"
_NO_LOCK = contextlib.nullcontext()


# ----------------------------------------------------------------------------- recolouring


@dataclass(frozen=True)
class Highlight:
    """Gaussians that the viewer renders in one flat colour.

    mask: [N] bool on the model's device, N = the model's Gaussians when it was made (a
        model that densified since ignores it).
    rgb: [3] float32 in 0..1 on the same device.
    submitted: time.perf_counter() when the query behind it was submitted (for latency).
    """

    mask: Tensor
    rgb: Tensor
    submitted: float = 0.0

    @classmethod
    def of_ids(cls, ids, n: int, rgb, device, submitted: float = 0.0) -> "Highlight":
        """From Gaussian ids [M] (any integer array), n Gaussians, rgb 0..255 or 0..1 [3]."""
        mask = torch.zeros(n, dtype=torch.bool, device=device)
        ids = torch.as_tensor(np.asarray(ids, dtype=np.int64))
        if ids.numel():
            mask[ids.to(device)] = True
        c = torch.as_tensor(np.asarray(rgb, dtype=np.float32))
        if float(c.max()) > 1.0:
            c = c / 255.0
        return cls(mask, c.to(device), submitted)


def recolour(colors: Tensor, mask: Tensor, rgb: Tensor) -> Tensor:
    """Colours as splatfacto passes them to ``rasterization``, the masked rows in flat ``rgb``.

    Args:
        colors: [N, B, 3] SH coefficients (B = (degree + 1)^2), or [N, 3] colours in 0..1
            (splatfacto with sh_degree 0 passes sigmoid'ed colours).
        mask: [N] bool.
        rgb: [3] in 0..1.
    Returns:
        A new tensor like ``colors``: masked rows render as ``rgb`` from every side (band 0
        set so that 0.5 + C0 * dc = rgb, higher bands zero); the others unchanged.
    """
    if mask.shape[0] != colors.shape[0]:
        raise ValueError(f"highlight mask has {mask.shape[0]} rows but the colours have {colors.shape[0]}")
    rgb = rgb.to(device=colors.device, dtype=colors.dtype)
    if colors.dim() == 3:
        flat = torch.zeros_like(colors[:1])
        flat[0, 0] = rgb_to_sh_dc(rgb)
        return torch.where(mask[:, None, None], flat, colors)
    return torch.where(mask[:, None], rgb, colors)


# ----------------------------------------------------------------------------- the scene behind the panel


def open_model_scene(model, run_dir: Optional[Path], *, text_encoder=None, transform=None, applied_transform=None):
    """The model's Gaussians and their store as a :class:`lang_splat_vdb.scene.Scene`.

    Args:
        model: a LangSplatVDBModel (training frame Gaussians, ``model.store``, config).
        run_dir: the run folder (the store is <run_dir>/store unless the config says
            otherwise); may be None when ``model.store`` is open.
        text_encoder: the text side of the encoder that made the embeddings (anything with
            ``encode_text``); None builds the model config's ``semantics.encoder``.
        transform: (dataparser transform [3, 4], scale) as nerfstudio's dataparser gives them;
            None reads <run_dir>/dataparser_transforms.json.
        applied_transform: the dataset's "applied_transform" [3, 4] if it has one
            (:func:`lang_splat_vdb.reconstruct.applied_transform_of`); with the transform it
            makes the capture -> training map (:class:`~lang_splat_vdb.reconstruct.DataparserTransform`).
    Returns:
        (scene, owned): owned is True when the store was opened here (the caller closes it
        with scene.close()), False when it is the model's own (``model.store``).
    Raises:
        RunError / StoreError (ValueErrors) saying what is missing or does not belong.
    """
    from lang_splat_vdb.reconstruct import DataparserTransform
    from lang_splat_vdb.scene import RUN_FORMAT, RUN_VERSION, RunError, Scene
    from lang_splat_vdb.store import StoreError

    if transform is None:
        if run_dir is None:
            raise RunError("the panel needs the run folder (for dataparser_transforms.json); the viewer did not give one")
        frames = DataparserTransform.read(run_dir, applied_transform)
    else:
        frames = DataparserTransform(transform[0], transform[1], applied_transform)

    store, owned = model.store, False
    if store is None:
        store, owned = _open_run_store(model, run_dir), True
    try:
        prov = getattr(store, "provenance", None)
        encoder = text_encoder
        if encoder is None:
            encoder = _build_text_encoder(model.config.semantics.encoder, prov)
        from lang_splat_vdb.query import TextEmbedder

        embedder = TextEmbedder(encoder)
        dim = getattr(encoder, "embed_dim", None)
        if prov is not None and dim is not None and int(dim) != int(prov.encoder_dim):
            raise RunError(f"the text encoder gives {dim}-d embeddings but the store holds {prov.encoder_dim}-d ones "
                           f"({prov.encoder_name}); query with the encoder the run was embedded with")
        # The store holds the Gaussians some mask saw (point id = Gaussian id): at most all of them.
        n_points = int(store.count())
        if n_points > model.num_points:
            raise StoreError(
                f"the store holds {n_points} Gaussians but the viewer shows only {model.num_points}: it was embedded at "
                f"another state of the scene. Embed this state: {_embed_command(run_dir)} (or wait for the "
                "training's next embedding)"
            )
        gaussians = model.get_gaussians()
        info = {
            "format": RUN_FORMAT,
            "version": RUN_VERSION,
            "scene": {"kind": "nerfstudio", "config": "config.yml", "n_gaussians": model.num_points,
                      "fingerprint": None if prov is None else prov.checkpoint_sha256},
            "frames": {"model": "training", "model_to_capture": frames.training_to_capture.tolist(),
                       "capture_to_training": frames.capture_to_training.tolist()},
            "provenance": {} if prov is None else dataclasses.asdict(prov),
            "n_embedded": n_points,
            "embedded_ids": None,
            "query": {"cosine_threshold": float(model.config.query_threshold)},
        }
        return Scene(Path(run_dir) if run_dir is not None else Path("."), info, gaussians, store, embedder, None), owned
    except BaseException:
        if owned:
            store.close()
        raise


def _open_run_store(model, run_dir: Optional[Path]):
    """The run's store, when it was built from exactly the Gaussians the model holds."""
    import copy

    from lang_splat_vdb.reconstruct import scene_fingerprint
    from lang_splat_vdb.scene import ReadOnlyIvfStore, RunError
    from lang_splat_vdb.store import Provenance, StoreError, open_store

    cfg = copy.deepcopy(model.config.store)
    cfg.progress = False
    if cfg.backend != "edge":
        raise RunError(
            f"this run's store is a Qdrant server ({cfg.url}); the panel queries a remote store only in the process "
            "that embedded into it (ns-train). Query it with `lsvdb query` or `lsvdb serve`"
        )
    if cfg.path is None:
        if run_dir is None:
            raise RunError("no language embedding in this viewer yet, and no run folder to look for one in")
        cfg.path = Path(run_dir) / "store"
    manifest_path = Path(cfg.path) / "manifest.json"
    if not manifest_path.is_file():
        raise RunError(
            f"no language embedding yet ({manifest_path} does not exist): ns-train langsplat-vdb embeds the scene at "
            f"the end of training, or run `{_embed_command(run_dir)}`"
        )
    try:
        manifest = json.loads(manifest_path.read_text())
        prov = Provenance(**manifest["provenance"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise StoreError(f"cannot read the store's manifest {manifest_path} ({e}); embed the run again") from e
    mine = scene_fingerprint(dict(model.gauss_params.items()))
    if prov.checkpoint_sha256 != mine:
        raise StoreError(
            f"the store at {cfg.path} was built from other Gaussians (scene {prov.checkpoint_sha256[:12]}, the viewer "
            f"shows {mine[:12]}): it belongs to another run or another checkpoint. Embed this one: "
            f"{_embed_command(run_dir)}"
        )
    engine = manifest.get("engine") or {}
    cfg = dataclasses.replace(cfg, **{k: v for k, v in engine.items() if k in {f.name for f in dataclasses.fields(cfg)}})
    try:
        return open_store(cfg, prov)
    except StoreError as e:
        if "another process" in str(e):  # a running `lsvdb serve` owns it: read its index files
            return ReadOnlyIvfStore(cfg.path, prov)
        raise


def _embed_command(run_dir: Optional[Path]) -> str:
    return f"lsvdb embed {Path(run_dir) / 'config.yml' if run_dir is not None else '<run>/config.yml'}"


def _build_text_encoder(encoder_config, prov):
    """The configured open_clip encoder, refused when the store was embedded with another."""
    from lang_splat_vdb.scene import RunError

    s = encoder_config.settings()
    name = f"{s['encoder']}:{s['model_name']}/{s['weights']}"
    if prov is not None and prov.encoder_name != name:
        raise RunError(f"the store was embedded with {prov.encoder_name}, but the run's config names {name}; "
                       "set --pipeline.model.semantics.encoder.* to the encoder that embedded it")
    return encoder_config.setup()


# ----------------------------------------------------------------------------- the panel


class LanguagePanel(ViewerElement):
    """The language query panel (see the module docstring); a model attribute.

    Args:
        model: the LangSplatVDBModel (held weakly: the model owns the panel).
        control: the model's ViewerControl (the viewer fills it in when it starts).

    Attributes a caller may set before the first query:
        text_encoder: the text encoder (None: the run's configured one, built on first use).
        run_dir: the run folder (None: the folder of the viewer's log file).

    Python API (what the buttons call): :meth:`search`, :meth:`clear`, :meth:`export`;
    :attr:`answer` is the last answer, :attr:`status` the panel's message line.
    """

    def __init__(self, model, control: Optional[ViewerControl] = None, name: str = "Language query"):
        super().__init__(name)
        self._model = weakref.ref(model)
        self.control = control
        self.text_encoder = None
        self.run_dir: Optional[Path] = None
        self.answer = None
        self.status = ""
        self.timings_ms: dict = {}
        self.server = None
        self._scene = None
        self._scene_key = None
        self._owned = False
        self._nodes: list = []
        # The controls (viser handles), made by install(); without them the panel works
        # from Python alone (search / clear / export), with the defaults.
        self.query = self.search_button = self.threshold = self.limit = self.colour = None
        self.recolour_on = self.boxes_on = self.clear_button = self.message = self.results = None
        self.export_choice = self.export_button = None
        # Threading state is made in install(): before it the panel is plain data, so the
        # model can still be deep-copied.
        self._lock = None
        self._timer_lock = None
        self._timer = None
        self._generation = 0

    @property
    def model(self):
        return self._model()

    # --- controls

    def _create_gui_handle(self, viser_server) -> None:
        gui = viser_server.gui
        self.query = gui.add_text("Query", "", hint="What to look for: 'mug', 'mug; kettle', 'chair but not the table'")
        self.search_button = gui.add_button("Search")
        threshold = float(self.model.config.query_threshold)
        self.threshold = gui.add_slider("Threshold", min=0.0, max=1.0, step=0.01, initial_value=threshold,
                                        hint="Cosine similarity a Gaussian must reach to match")
        self.limit = gui.add_number("Limit", 0, min=0, step=1, hint="At most this many Gaussians per phrase (0: no limit)")
        self.colour = gui.add_rgb("Highlight colour", DEFAULT_HIGHLIGHT_RGB)
        self.recolour_on = gui.add_checkbox("Recolour", True, hint="Render the matched Gaussians in the highlight colour")
        self.boxes_on = gui.add_checkbox("Boxes and labels", True)
        self.clear_button = gui.add_button("Clear")
        self.message = gui.add_markdown("")
        self.results = gui.add_markdown("")
        self.export_choice = gui.add_dropdown("Export", ("(no objects)",), "(no objects)", disabled=True)
        self.export_button = gui.add_button("Export PLY", disabled=True)
        self.gui_handle = self.query

    def install(self, viser_server) -> None:
        self.server = viser_server
        self._lock = threading.RLock()  # one query, export or restyle at a time
        self._timer_lock = threading.RLock()  # keystrokes must not wait for a query in flight
        self._create_gui_handle(viser_server)
        # Edits by a user re-run the query; values the panel sets itself (client None) do not.
        self.query.on_update(lambda e: e.client is not None and self._schedule(DEBOUNCE_S))
        self.search_button.on_click(lambda _: self._guarded(self.search))
        self.threshold.on_update(lambda e: e.client is not None and self.answer is not None and self._schedule(DEBOUNCE_S))
        self.limit.on_update(lambda e: e.client is not None and self.answer is not None and self._schedule(DEBOUNCE_S))
        self.colour.on_update(lambda _: self._guarded(self._restyle))
        self.recolour_on.on_update(lambda _: self._guarded(self._restyle))
        self.boxes_on.on_update(lambda _: self._guarded(self._draw_objects))
        self.clear_button.on_click(lambda _: self._guarded(self.clear))
        self.export_button.on_click(lambda event: self._guarded(self.export, client=event.client))

    def remove(self) -> None:
        self.release_store()
        for h in ("query", "search_button", "threshold", "limit", "colour", "recolour_on", "boxes_on",
                  "clear_button", "message", "results", "export_choice", "export_button"):
            handle = getattr(self, h, None)
            if handle is not None:
                handle.remove()
        self.gui_handle = None

    # --- actions

    def search(self, text: Optional[str] = None, threshold=None, limit=None):
        """Run a query now (the Search button): text -> matches -> objects; recolours, draws
        and lists them. Returns the Answer (None for an empty query).

        Args:
            text: the query (default: the Query box; given, it is also put in the box).
            threshold: cosine threshold (default: the slider).
            limit: most Gaussians per phrase, 0 or None for no limit (default: the box).
        Raises:
            ValueError (RunError, StoreError, bad values) for what the panel shows as a message.
        """
        from lang_splat_vdb.query import check_limit, check_threshold
        from lang_splat_vdb.store import StoreFilter

        submitted = time.perf_counter()
        with self._lock or threading.RLock():
            self._bump()  # a typed query still waiting is overtaken by this one
            if text is None:
                text = self.query.value if self.server is not None else ""
            elif self.server is not None and self.query.value != text:
                self.query.value = text
            if not isinstance(text, str) or not text.strip():
                self.clear(keep_text=True)
                return None
            threshold = check_threshold(self._value(self.threshold, self.model.config.query_threshold)
                                        if threshold is None else threshold, "cosine")
            limit = self._value(self.limit, 0) if limit is None else limit
            if isinstance(limit, float) and limit.is_integer():
                limit = int(limit)
            limit = None if limit == 0 else check_limit(limit)
            scene = self._current_scene()
            answer = scene.answer(text, threshold=threshold, limit=limit, filter=StoreFilter(min_n_obs=1))
            t_answer = time.perf_counter()
            self.answer = answer
            self._submitted = submitted
            self._restyle()
            t_highlight = time.perf_counter()
            self._draw_objects()
            self._list_objects()
            t_done = time.perf_counter()
            self.timings_ms = dict(answer.timings_ms)
            self.timings_ms.update(
                highlight=1e3 * (t_highlight - t_answer),
                draw_and_list=1e3 * (t_done - t_highlight),
                until_highlight=1e3 * (t_highlight - submitted),
                total=1e3 * (t_done - submitted),
            )
            n = sum(len(ids) for ids, _ in answer.matches.values())
            self._say(f"{len(answer.objects)} object(s), {n:,} Gaussians matched in {self.timings_ms['total']:.0f} ms"
                      + "".join(f"  \n{w}" for w in answer.warnings))
            return answer

    def clear(self, keep_text: bool = False) -> None:
        """Forget the query: no highlight, no boxes, no results."""
        with self._lock or threading.RLock():
            self._bump()
            self.answer = None
            model = self.model
            if model is not None:
                model.highlight = None
            self._remove_nodes()
            if self.server is not None:
                if not keep_text:
                    self.query.value = ""
                self.results.content = ""
                self._set_export_options([])
            self._say("")
            self._rerender()

    def export(self, index: Optional[int] = None, path: Optional[Path] = None, client=None) -> Path:
        """Write object ``index`` of the last answer (default: the one chosen in the panel)
        as a 3DGS PLY in the capture frame; returns its path (default
        <run>/exports/<query>-<n>.ply) and sends it to ``client``'s browser if given."""
        from lang_splat_vdb.export import export_ply

        with self._lock or threading.RLock():
            if self.answer is None or not self.answer.objects:
                raise ValueError("nothing to export: run a query that finds an object first")
            if index is None:
                index = self._chosen_index()
            objects = self.answer.objects[:MAX_LISTED]
            if not 0 <= index < len(objects):
                raise ValueError(f"object {index + 1} does not exist; the query found {len(objects)} (1..{len(objects)})")
            obj = objects[index]
            if path is None:
                run_dir = self._run_dir()
                slug = re.sub(r"[^A-Za-z0-9]+", "-", obj.label).strip("-").lower() or "object"
                path = Path(run_dir) / "exports" / f"{slug}-{index + 1}.ply"
            path = Path(path)
            path.parent.mkdir(parents=True, exist_ok=True)
            written = export_ply(self._scene, obj, path, frame="capture")
            if client is not None:
                client.send_file_download(written.name, written.read_bytes())
            self._say(f"Wrote {obj.n_gaussians:,} Gaussians of {obj.label!r} to {written}")
            return written

    def release_store(self) -> None:
        """Close the store if the panel opened it (the model is about to embed again, or
        the viewer closes); the next query opens what is there then."""
        with self._lock or threading.RLock():
            if self._scene is not None and self._owned:
                self._scene.close()
            self._scene, self._scene_key, self._owned = None, None, False

    # --- what the actions share

    def _current_scene(self):
        model = self.model
        if model is None:
            raise ValueError("the model is gone")
        key = (id(model.store), model.num_points)
        if self._scene is not None and self._scene_key == key:
            return self._scene
        self.release_store()
        if self.text_encoder is None:
            self._say("Loading the text encoder (first query) ...")
        transform, applied = self._frames()
        scene, owned = open_model_scene(model, self._run_dir_or_none(), text_encoder=self.text_encoder,
                                        transform=transform, applied_transform=applied)
        self.text_encoder = scene.embedder.encoder
        self._scene, self._scene_key, self._owned = scene, key, owned
        return scene

    def _restyle(self) -> None:
        """Set the model's highlight from the last answer, colour and switch; rerender."""
        with self._lock or threading.RLock():
            model = self.model
            if model is None:
                return
            answer = self.answer
            on = self._value(self.recolour_on, True)
            if answer is None or not on:
                model.highlight = None
            else:
                ids = [ids for ids, _ in answer.matches.values()]
                ids = np.concatenate(ids) if ids else np.zeros(0, np.int64)
                rgb = self._value(self.colour, DEFAULT_HIGHLIGHT_RGB)
                model.highlight = None if len(ids) == 0 else Highlight.of_ids(
                    ids, model.num_points, rgb, model.means.device, getattr(self, "_submitted", time.perf_counter()))
            self._rerender()

    def _draw_objects(self) -> None:
        """Boxes (the capture-frame axis-aligned box, which is a rotated box in the viewer)
        and labels at the listed objects."""
        with self._lock or threading.RLock():
            self._remove_nodes()
            if self.server is None or self.answer is None or not self._value(self.boxes_on, True):
                return
            self._add_nodes()

    def _add_nodes(self) -> None:
        to_training = self._scene.to_frame
        scale = VISER_NERFSTUDIO_SCALE_RATIO
        with self.server.atomic():
            for i, obj in enumerate(self.answer.objects[:MAX_LISTED]):
                corners = box_corners(obj.aabb_min, obj.aabb_max)
                path = to_training(corners[_BOX_PATH], "training") * scale
                name = f"{SCENE_NODE}/{i:02d}"
                self._nodes.append(self.server.scene.add_spline_cubic_bezier(
                    f"{name}/box", positions=path, control_points=_straight_controls(path), line_width=2.0, color=BOX_RGB))
                # The label sits over the centroid at the box's top in the viewer's up
                # direction (training z), whatever the capture frame's up is.
                above = to_training(obj.centroid[None], "training")[0]
                above[2] = to_training(corners, "training")[:, 2].max()
                self._nodes.append(self.server.scene.add_label(f"{name}/label", f"{i + 1}. {obj.label}",
                                                               position=above * scale))

    def _list_objects(self) -> None:
        if self.server is None:
            return
        answer = self.answer
        lines = []
        for i, o in enumerate(answer.objects[:MAX_LISTED]):
            c, e = o.centroid, o.extent
            lines.append(f"**{i + 1}. {o.label}** · {o.n_gaussians:,} Gaussians · score {o.mean_score:.2f}  \n"
                         f"centre ({c[0]:.3f}, {c[1]:.3f}, {c[2]:.3f}) · size {e[0]:.3f} × {e[1]:.3f} × {e[2]:.3f}")
        if len(answer.objects) > MAX_LISTED:
            lines.append(f"... and {len(answer.objects) - MAX_LISTED} more")
        if not answer.objects:
            lines.append("No object: nothing reached the threshold (lower it, or try other words).")
        else:
            lines.append("_Capture frame (the dataset's transforms.json), its units._")
        self.results.content = "\n\n".join(lines)
        self._set_export_options([f"{i + 1}. {o.label}" for i, o in enumerate(answer.objects[:MAX_LISTED])])

    def _set_export_options(self, options: Sequence[str]) -> None:
        if options:
            self.export_choice.options = tuple(options)
            self.export_choice.value = options[0]
        else:
            self.export_choice.options = ("(no objects)",)
            self.export_choice.value = "(no objects)"
        self.export_choice.disabled = not options
        self.export_button.disabled = not options

    def _chosen_index(self) -> int:
        if self.server is None:
            return 0
        m = re.match(r"(\d+)\.", str(self.export_choice.value))
        return int(m.group(1)) - 1 if m else 0

    def _remove_nodes(self) -> None:
        for h in self._nodes:
            h.remove()
        self._nodes = []

    def _say(self, message: str) -> None:
        self.status = message
        if self.server is not None:
            self.message.content = message

    def _rerender(self) -> None:
        viewer = getattr(self.control, "viewer", None) if self.control is not None else None
        if viewer is not None:
            viewer._trigger_rerender()  # interrupts the frame in flight; cb_hook would wait for it
        elif self.server is not None:
            self.cb_hook(self)

    def _bump(self) -> int:
        """A new request: the waiting typed query (if any) will not run. Returns its number."""
        with self._timer_lock or _NO_LOCK:
            self._generation += 1
            if self._timer is not None:
                self._timer.cancel()
                self._timer = None
            return self._generation

    def _schedule(self, delay: float) -> None:
        """Run the query after `delay` seconds unless something newer comes first."""
        with self._timer_lock:
            generation = self._bump()

            def run():
                if self._generation == generation:
                    self._guarded(self.search)

            self._timer = threading.Timer(delay, run)
            self._timer.daemon = True
            self._timer.start()

    def _guarded(self, action, *args, **kwargs):
        """Run a GUI action; what goes wrong becomes the panel's message, never an exception
        in viser's callback thread."""
        try:
            return action(*args, **kwargs)
        except ValueError as e:  # RunError, StoreError and bad values: the user can act on them
            self._say(f"**{e}**")
        except Exception as e:  # noqa: BLE001  the viewer must keep running
            traceback.print_exc()
            self._say(f"**Error: {type(e).__name__}: {e}**")
        return None

    @staticmethod
    def _value(handle, default):
        return default if handle is None else handle.value

    def _run_dir_or_none(self) -> Optional[Path]:
        if self.run_dir is not None:
            return Path(self.run_dir)
        viewer = getattr(self.control, "viewer", None) if self.control is not None else None
        log = getattr(viewer, "log_filename", None)
        return Path(log).parent if log is not None else None

    def _run_dir(self) -> Path:
        d = self._run_dir_or_none()
        if d is None:
            raise ValueError("no run folder: set panel.run_dir, or give an export path")
        return d

    def _frames(self):
        """((dataparser transform [3, 4], scale), the dataset's applied_transform [3, 4] or None)
        from the viewer's datamanager when there is one (else (None, None): read from the run)."""
        viewer = getattr(self.control, "viewer", None) if self.control is not None else None
        dm = getattr(getattr(viewer, "pipeline", None), "datamanager", None)
        outputs = getattr(dm, "train_dataparser_outputs", None)
        if outputs is None:
            return None, None
        from lang_splat_vdb.reconstruct import applied_transform_of

        transform = (outputs.dataparser_transform.detach().cpu().numpy(), float(outputs.dataparser_scale))
        data = getattr(getattr(getattr(dm, "config", None), "dataparser", None), "data", None)
        return transform, applied_transform_of(data)


# ----------------------------------------------------------------------------- geometry


def box_corners(lo, hi) -> np.ndarray:
    """[8, 3] corners of the box [lo, hi]; corner k takes hi on axis a when bit a of k is set."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    bits = (np.arange(8)[:, None] >> np.arange(3)) & 1
    return np.where(bits == 1, hi, lo)


# One stroke over all 12 edges (8 odd-degree corners: 3 edges twice): bottom loop, up, top
# loop, then the other three uprights.
_BOX_PATH = np.array([0, 1, 3, 2, 0, 4, 5, 7, 6, 4, 5, 1, 3, 7, 6, 2])


def _straight_controls(path: np.ndarray) -> np.ndarray:
    """Bezier control points [2 (P - 1), 3] that make each segment of a path straight."""
    a, b = path[:-1], path[1:]
    return np.stack([a + (b - a) / 3.0, a + 2.0 * (b - a) / 3.0], 1).reshape(-1, 3)
