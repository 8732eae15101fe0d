"""The interactive tools (sam4d_lite.apps): the annotator driven through its Python side, its
export read back by data_synth and by the training data loader, and both servers rendered in
headless Chromium (skipped where no Chromium is installed; `make test` installs Debian's as root).

The screenshots go through the Chrome DevTools protocol rather than `chromium --screenshot`: with
`--virtual-time-budget` the page is captured before viser's image textures load (they decode
asynchronously), and without it the capture comes before the websocket has delivered the scene.
Polling real-time captures until the 3D view is drawn is both reliable and quick.
"""

import json
import os
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch

from data_synth import SceneConfig, generate_sequence, load_sequence, save_sequence
from sam4d_lite.apps import Annotator, check_sequence_dir
from sam4d_lite.apps.annotator import ImagePanel, pick_point
from sam4d_lite.apps.scene_viewer import free_port
from sam4d_lite.modeling.model import SAM4DLite
from sam4d_lite.predictor import SAM4DPredictor
from sam4d_lite.train import tiny_config

CAM = "FRONT"


@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory):
    seq = generate_sequence(SceneConfig(seed=3, num_frames=3, image_width=96, image_height=64, lidar_columns=256))
    return save_sequence(seq, tmp_path_factory.mktemp("apps") / "seq3")


@pytest.fixture(scope="module")
def seq(seq_dir):
    return load_sequence(seq_dir)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """The tiny model gains nothing from threads; on a busy 2-core machine they only oversubscribe."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture()
def predictor():
    torch.manual_seed(0)
    return SAM4DPredictor(SAM4DLite(tiny_config()))


def _targets(seq, frame=0):
    """Two objects off the ground (cars, buildings, trees, ...) seen by both the camera and the
    LiDAR on ``frame``, largest in the image first, each with a pixel inside it and a LiDAR point."""
    fr = seq.frames[frame]
    inst, pinst = fr.instance_maps[CAM], fr.point_instance
    ground = {c.id for c in seq.classes if c.name in ("road", "lane_marking", "sidewalk", "curb", "terrain")}
    cls = {i.id: i.class_id for i in seq.instances}
    ids, counts = np.unique(inst[inst > 0], return_counts=True)
    out = []
    for oid in ids[np.argsort(-counts)]:
        if cls[int(oid)] not in ground and (pinst == oid).sum() >= 5:
            vv, uu = np.nonzero(inst == oid)
            k = np.argmin((uu - uu.mean()) ** 2 + (vv - vv.mean()) ** 2)
            if inst[vv[k], uu[k]] == oid:
                out.append((int(oid), (float(uu[k]), float(vv[k])), fr.points[np.flatnonzero(pinst == oid)[0]]))
        if len(out) == 2:
            return out
    raise AssertionError("the test scene needs two instances seen by camera and LiDAR")


# ------------------------------------------------------------------------------ pure geometry


def test_image_panel_maps_rays_to_pixels_and_points_pick_the_nearest(seq):
    panel = ImagePanel.for_camera(seq.cameras[CAM])
    eye = np.array([-20.0, 1.0, 14.0])
    for u, v in [(0, 0), (95, 63), (40.5, 17.25), (10, 50)]:
        hit = panel.pixel_of_ray(eye, panel.point_of_pixel(u, v) - eye)
        assert hit is not None and np.allclose(hit[1:], (u, v), atol=1e-6)
    # the first row is at the top of the upright screen, the first column on the left (seen from behind)
    assert panel.point_of_pixel(0, 0)[2] > panel.point_of_pixel(0, 63)[2]
    assert panel.point_of_pixel(0, 0)[1] > panel.point_of_pixel(95, 0)[1]
    assert panel.pixel_of_ray(eye, -(panel.position - eye)) is None  # pointing away
    assert panel.pixel_of_ray(eye, [0.0, 0.0, -1.0]) is None  # parallel to the screen
    pts = np.array([[10.0, 0.0, 0.0], [20.0, 0.05, 0.0], [10.0, 3.0, 0.0]])
    assert pick_point(pts, [0, 0, 0], [1, 0, 0])[0] == 0  # both on the ray: the nearer wins
    assert pick_point(pts, [0, 0, 0], [0, 1, 0]) is None
    assert pick_point(pts, [30, 0, 0], [-1, 0, 0])[0] == 1


def test_bad_folders_give_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="sequence_dir: .* does not exist"):
        Annotator(tmp_path / "missing")
    with pytest.raises(ValueError, match="sequence_dir: .*not a sequence folder"):
        check_sequence_dir(tmp_path)
    from sam4d_lite.apps import SceneViewer

    with pytest.raises(ValueError, match="sequence_dir: .* is not a folder"):
        SceneViewer(Path(__file__))
    for cmd in ("annotate", "scene"):
        r = subprocess.run([sys.executable, "-m", "sam4d_lite.cli", cmd, str(tmp_path / "nope")],
                           capture_output=True, text=True, timeout=60, check=False)
        assert r.returncode == 2 and "argument DIR" in r.stderr and "does not exist" in r.stderr, r.stderr


# ------------------------------------------------------------------------------ the annotator


def test_annotator_clicks_propagate_export_and_reload(seq_dir, seq, predictor, tmp_path):
    ann = Annotator(seq_dir, predictor=predictor, camera=CAM)
    (_, uv, _), (_, _, p) = _targets(seq)
    N0 = len(seq.frames[0].points)
    oid1 = ann.new_object()
    masks = ann.add_click(0, "img", uv)
    assert set(masks) == {oid1} and masks[oid1]["img"].shape == (64, 96) and masks[oid1]["pts"].shape == (N0,)
    oid2 = ann.new_object()
    ann.add_click(0, "pts", p)  # a LiDAR click: metres in the LiDAR frame
    ann.add_click(0, "pts", seq.frames[0].points[0], positive=False)
    assert ann.current == oid2 and [c.modality for c in ann.objects[oid2].clicks] == ["pts", "pts"]
    with pytest.raises(ValueError, match="frame"):
        ann.add_click(7, "img", uv)
    with pytest.raises(ValueError, match="outside"):
        ann.add_click(0, "img", (500, 10))
    assert ann.propagate() == seq.num_frames
    ann.select_object(oid1)
    ann.add_click(2, "img", uv, positive=False)  # a correction on a propagated frame
    assert ann.objects[oid1].clicks[-1].frame == 2
    ann.propagate()
    out = ann.export(tmp_path / "labels")
    back = load_sequence(out)  # the public format, read by the generator's own loader
    for t in range(seq.num_frames):
        img, pts = ann.labels(t)
        assert np.array_equal(back.frames[t].instance_maps[CAM], img)
        assert np.array_equal(back.frames[t].point_instance, pts)
        for k in ("images", "depths", "semantic_maps"):
            assert np.array_equal(getattr(back.frames[t], k)[CAM], getattr(seq.frames[t], k)[CAM])
        assert np.array_equal(back.frames[t].points, seq.frames[t].points)
    doc = json.loads((out / "masklets.json").read_text())
    assert doc["format"] == "sam4d-lite-masklets"
    assert [m["id"] for m in doc["masklets"]] == [i.id for i in back.instances]
    assert back.extra["masklets"] == doc["masklets"]
    # reloading: the export is a sequence folder the annotator (and everything else) opens
    again = Annotator(out, predictor=predictor, camera=CAM)
    assert again.sequence.num_frames == seq.num_frames
    with pytest.raises(ValueError, match="out_dir"):
        ann.export(seq_dir)


class OraclePredictor:
    """A stand-in predictor with the ``SAM4DPredictor`` API whose masks are the true instance under
    an object's first positive click: the export's labels are then known exactly."""

    def init_state(self, sequence, camera="FRONT"):
        return {"seq": sequence, "camera": camera, "target": {}}

    def _logits(self, state, t, ids):
        fr = state["seq"].frames[t]
        tg = [state["target"].get(i, -1) for i in ids]
        img = np.stack([np.where(fr.instance_maps[state["camera"]] == g, 10.0, -10.0) for g in tg])
        pts = np.stack([np.where(fr.point_instance == g, 10.0, -10.0) for g in tg])
        return t, list(ids), {"img": torch.tensor(img), "pts": torch.tensor(pts)}

    def add_new_points_or_box(self, state, frame_idx, obj_id, points, labels, modality="img", clear_old_points=True):
        fr, (xy,) = state["seq"].frames[frame_idx], np.asarray(points, np.float64)
        if obj_id not in state["target"] and labels[0] == 1:
            if modality == "img":
                state["target"][obj_id] = int(fr.instance_maps[state["camera"]][round(xy[1]), round(xy[0])])
            else:
                state["target"][obj_id] = int(fr.point_instance[np.argmin(np.linalg.norm(fr.points - xy, axis=1))])
        return self._logits(state, frame_idx, state["target"])

    def propagate_in_video(self, state, start_frame_idx=None, reverse=False):
        frames = range(state["seq"].num_frames)
        for t in (reversed(frames[:start_frame_idx + 1]) if reverse else frames):
            yield self._logits(state, t, state["target"])

    def remove_object(self, state, obj_id):
        del state["target"][obj_id]


def test_export_holds_the_annotated_objects_and_trains(seq_dir, seq, tmp_path):
    from sam4d_lite.data import ClipDataset

    ann = Annotator(seq_dir, predictor=OraclePredictor(), camera=CAM)
    (a, uv, _), (b, _, p) = _targets(seq)
    ann.new_object(obj_id=5)
    ann.add_click(0, "img", uv)
    ann.new_object(obj_id=9, class_id=3)  # a class chosen by the user (cyclist), kept as given
    ann.add_click(1, "pts", p)
    ann.propagate()
    back = load_sequence(ann.export(tmp_path / "labels"))
    for t, fr in enumerate(seq.frames):
        want_img = np.where(fr.instance_maps[CAM] == a, 5, np.where(fr.instance_maps[CAM] == b, 9, 0))
        want_pts = np.where(fr.point_instance == a, 5, np.where(fr.point_instance == b, 9, 0))
        assert np.array_equal(back.frames[t].instance_maps[CAM], want_img)
        assert np.array_equal(back.frames[t].point_instance, want_pts)
        # boxes name the annotated object holding their points; the others get track id 0
        for box, src in zip(back.frames[t].boxes, fr.boxes):
            assert box[0] == {a: 5, b: 9}.get(int(src[0]), 0)
    true_class = {i.id: i.class_id for i in seq.instances}
    assert {i.id: i.class_id for i in back.instances} == {5: true_class[a], 9: 3}
    doc = json.loads((Path(tmp_path / "labels") / "masklets.json").read_text())
    m5 = doc["masklets"][0]
    assert m5["id"] == 5 and m5["frames_img"] and m5["volume"] > 0 and 0.5 <= m5["score"] <= 1.0
    assert m5["clicks"] == [{"frame": 0, "modality": "img", "xy": list(uv), "positive": True}]
    # the training loader takes the export as pseudo labels (masklets.json's score and volume)
    ds = ClipDataset([tmp_path / "labels"], clip_len=3, labels="pseudo", min_score=0.3, min_volume=1,
                     min_pixels=1, min_points=1, max_coverage=1.0, exclude_classes=(), augment=False)
    clip = ds[0]
    assert set(clip.obj_ids) <= {5, 9} and clip.obj_ids


# ------------------------------------------------------------------------------ browsers


class Chromium:
    """Headless Chromium driven through the DevTools protocol (websockets, a viser dependency)."""

    def __init__(self, exe: str, width: int = 800, height: int = 600):
        from websockets.sync.client import connect

        self.profile = tempfile.mkdtemp(prefix="sam4d-chromium-")
        self.proc = subprocess.Popen(
            [exe, "--headless=new", "--no-sandbox", "--disable-gpu", "--use-gl=angle", "--use-angle=swiftshader",
             "--enable-unsafe-swiftshader", f"--window-size={width},{height}", "--remote-debugging-port=0",
             f"--user-data-dir={self.profile}", "--no-first-run", "--no-default-browser-check", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        port_file = Path(self.profile) / "DevToolsActivePort"
        for _ in range(300):
            if port_file.is_file() and port_file.read_text().strip():
                break
            if self.proc.poll() is not None:
                raise RuntimeError(f"{exe} exited with code {self.proc.returncode}")
            time.sleep(0.1)
        port = int(port_file.read_text().split()[0])
        tabs = json.load(urllib.request.urlopen(f"http://127.0.0.1:{port}/json", timeout=10))
        self.ws = connect(next(t for t in tabs if t["type"] == "page")["webSocketDebuggerUrl"], max_size=None)
        self.n = 0
        self.call("Page.enable")
        self.call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False)

    def call(self, method: str, **params) -> dict:
        self.n += 1
        self.ws.send(json.dumps({"id": self.n, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv(timeout=30))
            if msg.get("id") == self.n:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})

    def open(self, url: str, timeout: float = 30.0) -> None:
        """Navigate and wait for the page's load event."""
        self.call("Page.navigate", url=url)
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            msg = json.loads(self.ws.recv(timeout=timeout))
            if msg.get("method") == "Page.loadEventFired":
                return
        raise TimeoutError(f"{url} did not load in {timeout} s")

    def click(self, x: float, y: float) -> None:
        for kind in ("mouseMoved", "mousePressed", "mouseReleased"):
            self.call("Input.dispatchMouseEvent", type=kind, x=float(x), y=float(y), button="left",
                      buttons=1 if kind == "mousePressed" else 0, clickCount=1)

    def screenshot(self) -> np.ndarray:
        import base64

        import cv2

        png = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]

    def wait_for(self, ok, timeout: float = 30.0) -> np.ndarray:
        """Screenshots until ``ok(image)`` holds and the page has settled (two equal screenshots in
        a row: the scene's messages are all drawn); the last one on timeout."""
        t_end = time.monotonic() + timeout
        prev = None
        while True:
            img = self.screenshot()
            if (ok(img) and prev is not None and np.array_equal(img, prev)) or time.monotonic() > t_end:
                return img
            prev = img
            time.sleep(0.5)

    def close(self) -> None:
        try:
            self.ws.close()
        finally:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
            shutil.rmtree(self.profile, ignore_errors=True)


@pytest.fixture(scope="module")
def browser():
    exe = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome") if shutil.which(n)), None)
    if exe is None:
        why = ("no headless Chromium found: install Debian's `chromium` package (apt-get install chromium; "
               "`make test` does it when run as root) to screenshot the apps")
        if os.environ.get("SAM4D_REQUIRE_BROWSER"):  # CI (.ci/run) must run these checks
            pytest.fail(why + " [SAM4D_REQUIRE_BROWSER is set]")
        pytest.skip(why)
    b = Chromium(exe)
    yield b
    b.close()


def busy(region: np.ndarray) -> tuple[int, float]:
    """(distinct colours at 4 bits per channel, pixel std) of an RGB region: a blank view has few."""
    q = (region // 16).reshape(-1, 3)
    return len(np.unique(q, axis=0)), float(region.std())


def changed(a: np.ndarray, b: np.ndarray) -> float:
    """Fraction of pixels that differ clearly between two screenshots of the same region."""
    return float((np.abs(a.astype(int) - b.astype(int)).max(-1) > 40).mean())


def test_annotator_app_in_a_browser(seq_dir, seq, predictor, browser, tmp_path):
    from sam4d_lite.apps import serve_annotator

    app = serve_annotator(seq_dir, port=free_port(), predictor=predictor, export_dir=tmp_path / "gui_labels")
    try:
        assert app.url.startswith("http://127.0.0.1:")
        (_, uv, _), (_, _, p) = _targets(seq)
        # a click on the image screen, as the browser sends it: a ray through the pixel (from just
        # in front of the screen, so that no LiDAR point is in the way)
        target = app.panel.point_of_pixel(*uv)
        eye = target - 3.0 * app.panel.rotation[:, 2] + [0.0, 0.0, 1.0]
        modality, xy = app.handle_ray(eye, target - eye)
        assert modality == "img" and np.allclose(xy, uv, atol=1e-6)
        # a click on a LiDAR point, from straight above it (the screen is upright: no hit)
        app.g_new.value = True  # what pressing "new object" does
        assert app.ann.current == 2
        modality, xy = app.handle_ray(p + [0.0, 0.0, 25.0], [0.0, 0.0, -1.0])
        assert modality == "pts" and np.linalg.norm(np.asarray(xy)[:2] - p[:2]) < 0.25
        assert app.handle_ray([0.0, 0.0, 50.0], [0.0, 0.0, 1.0]) is None  # into the sky
        app.g_propagate.value = True  # the propagate button
        assert all(t in app.ann.objects[1].logits["pts"] for t in range(seq.num_frames))
        app.g_frame.value = 2  # the frame slider redraws frame 2
        assert app.frame == 2 and len(app.h_points.points) == len(seq.frames[2].points)
        app.g_export.value = True  # the export button, to the default folder
        back = load_sequence(tmp_path / "gui_labels")
        assert np.array_equal(back.frames[2].point_instance, app.ann.labels(2)[1])

        browser.open(app.url)
        view = (slice(170, 560), slice(40, 450))  # left of the control panel, below the notice
        shot = browser.wait_for(lambda im: busy(im[view])[0] >= 30)
        _save(tmp_path / "annotator.png", shot)
        colours, std = busy(shot[view])
        assert colours >= 30 and std > 10, f"annotator 3D view looks blank ({colours} colours, std {std:.1f})"
        # a real mouse click on pixel (30, 20) of the image screen: the browser sends the ray, the
        # app turns it into that pixel and adds the prompt
        n = len(app.ann.clicks(2))
        browser.click(*_screen_pos(app, app.panel.point_of_pixel(30, 20)))
        t_end = time.monotonic() + 15
        while len(app.ann.clicks(2)) == n and time.monotonic() < t_end:
            time.sleep(0.2)
        assert len(app.ann.clicks(2)) == n + 1, "a mouse click in the browser did not reach the annotator"
        _, click = app.ann.clicks(2)[-1]
        assert click.modality == "img" and np.allclose(click.xy, (30, 20), atol=1.5), click
        app.h_points.visible = False  # the same page with an empty scene
        app.h_image.visible = False
        empty = browser.wait_for(lambda im: changed(im[view], shot[view]) > 0.05, timeout=15)
        assert changed(empty[view], shot[view]) > 0.05, "hiding the scene did not change the page: nothing was drawn"
    finally:
        app.stop()


def _screen_pos(app, point) -> tuple[float, float]:
    """Where the browser's camera shows a 3D point, in CSS pixels (viser's camera: OpenCV axes)."""
    from viser import transforms as vtf

    cam = next(iter(app.server.get_clients().values())).camera
    p = vtf.SO3(np.asarray(cam.wxyz)).as_matrix().T @ (np.asarray(point) - cam.position)
    f = cam.image_height / 2 / np.tan(cam.fov / 2)
    return cam.image_width / 2 + f * p[0] / p[2], cam.image_height / 2 + f * p[1] / p[2]


def _save(path, rgb) -> None:
    import cv2

    cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1]))


def test_scene_viewer_in_a_browser(seq_dir, browser, tmp_path):
    from sam4d_lite.apps import SceneViewer

    viewer = SceneViewer(seq_dir, frame=1, port=free_port())
    try:
        assert viewer.url.startswith("http://127.0.0.1:") and viewer.static == "mesh"
        viewer.show_frame(2)
        with pytest.raises(ValueError, match="frame"):
            viewer.show_frame(3)
        browser.open(viewer.url)
        view = (slice(40, 600), slice(0, 800))  # below meshcat's "Open Controls" bar
        shot = browser.wait_for(lambda im: busy(im[view])[0] >= 40)
        _save(tmp_path / "scene.png", shot)
        colours, std = busy(shot[view])
        assert colours >= 40 and std > 10, f"scene 3D view looks blank ({colours} colours, std {std:.1f})"
        for node in ("static", "trajectory", "lidar", "boxes", "ego"):
            viewer.vis[node].delete()
        empty = browser.wait_for(lambda im: changed(im[view], shot[view]) > 0.2, timeout=15)
        assert changed(empty[view], shot[view]) > 0.2, "deleting the scene did not change the page"
    finally:
        viewer.stop()


def test_scene_command_binds_localhost_and_prints_the_address(seq_dir):
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "sam4d_lite.cli", "scene", str(seq_dir), "--port", str(port),
                             "--static", "points"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert select.select([proc.stdout], [], [], 60)[0], "no output from `sam4d-lite scene` in 60 s"
        line = proc.stdout.readline()
        assert f"open http://127.0.0.1:{port}/static/" in line, line
        page = urllib.request.urlopen(f"http://127.0.0.1:{port}/static/", timeout=10).read()
        assert b"MeshCat" in page or b"meshcat" in page
        assert "type a frame number" in proc.stdout.readline()
        proc.stdin.write("2\n")  # show frame 2
        proc.stdin.flush()
        time.sleep(0.5)
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, proc.stderr.read()[-2000:]

