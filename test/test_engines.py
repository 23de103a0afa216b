"""CPU engine backends (ONNX Runtime, OpenVINO) behind Extractor: equal to torch, cached."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import clidd_ros.backends as backends
import clidd_ros.engines as engines
import clidd_ros.engines.cache as cache_module
from clidd_ros.backends import BACKENDS, EngineUnavailable, installed_engines, resolve_backend
from clidd_ros.engines.cache import CACHE_ENV, cache_dir
from clidd_ros.engines.export import Selection, parameters_sha256
from clidd_ros.engines.runners import RUNNERS
from clidd_ros.extractor import Extractor, image_to_tensor
from clidd_ros.model.config import VARIANTS
from clidd_ros.render import procedural_texture

INSTALLED = installed_engines()
needs_engines = pytest.mark.skipif(not INSTALLED, reason="no engine installed (pip install "
                                   ".[engines]); the dev requirements install both")
SIZE = (128, 160)  # small: nine variants x two engines stay within about a minute here
TOL = 1e-4
MIN_SHARED = 0.99
KEYPOINT_TOL = 1e-3


@pytest.fixture(scope="module", autouse=True)
def engine_cache(tmp_path_factory):
    """One private cache folder for this module (graphs exported once, shared by tests)."""
    with pytest.MonkeyPatch.context() as patch:
        folder = tmp_path_factory.mktemp("engine_cache")
        patch.setenv(CACHE_ENV, str(folder))
        yield folder


def _ties(points, scores, other, logits=None, radius: int = 2) -> np.ndarray:
    """Per keypoint: is it a tie, which float rounding may resolve either way? Ties: ``other``
    holds a keypoint within the NMS radius (or at the top-k cut) whose detection score is the
    same within 1e-4; or, given torch's (H, W) ``logits``, the keypoint's NMS window holds
    another pixel within 1e-4 of the window's max, the keypoint's own logit being one of them
    (NMS keeps a pixel equal to its window's max)."""
    if len(points) == 0:
        return np.zeros(0, bool)
    near = np.abs(points[:, None] - other.keypoints[None]).max(axis=2) <= radius
    same = np.abs(scores[:, None] - other.scores[None]) <= TOL
    at_cut = np.abs(scores - other.scores.min()) <= TOL if len(other) else np.zeros_like(scores)
    ties = (near & same).any(axis=1) | at_cut
    if logits is not None:
        for k, (x, y) in enumerate(np.round(points).astype(int)):
            window = logits[max(y - radius, 0):y + radius + 1, max(x - radius, 0):x + radius + 1]
            top = window.max()
            ties[k] |= logits[y, x] >= top - TOL and (window >= top - TOL).sum() >= 2
    return ties


@torch.inference_mode()
def torch_logits(extractor: Extractor, image: np.ndarray) -> np.ndarray:
    """The torch network's (H, W) detection logits of an image of a network size."""
    levels = extractor.model.backbone(image_to_tensor(image))
    return extractor.model.detect(levels)[0, 0].numpy()


def assert_same_features(reference, features, logits=None) -> float:
    """>= 99 % of torch's keypoints found again, and every other one (on either side) a tie
    within 1e-4 of a detection score; descriptors and scores of the shared ones within 1e-4.
    Returns the shared fraction."""
    assert features.descriptors.shape[1] == reference.descriptors.shape[1]
    # The same keypoint: the same pixel (sub-pixel ones: within 1e-3 px, the soft-argmax of
    # logits that differ by float rounding).
    distance = np.abs(reference.keypoints[:, None] - features.keypoints[None]).max(axis=2)
    nearest = distance.argmin(axis=1)
    pairs = [(i, j) for i, j in enumerate(nearest) if distance[i, j] <= KEYPOINT_TOL]
    shared = len(pairs) / max(len(reference), 1)
    assert shared >= MIN_SHARED, f"only {shared:.1%} of the keypoints are the same"
    ref_index, got_index = (np.array(side) for side in zip(*pairs, strict=True))
    np.testing.assert_allclose(features.descriptors[got_index],
                               reference.descriptors[ref_index], rtol=0, atol=TOL)
    np.testing.assert_allclose(features.scores[got_index], reference.scores[ref_index],
                               rtol=0, atol=TOL)
    for mine, other, kept in ((reference, features, ref_index), (features, reference, got_index)):
        rest = np.setdiff1d(np.arange(len(mine)), kept)
        ties = _ties(mine.keypoints[rest], mine.scores[rest], other, logits)
        assert ties.all(), f"keypoints {mine.keypoints[rest][~ties]} differ without a tie"
    return shared


@needs_engines
@pytest.mark.parametrize("variant", list(VARIANTS))
def test_every_variant_equal_to_torch(variant):
    rgb = procedural_texture(*SIZE, seed=VARIANTS[variant].c_sum)
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)  # through the engine's gray graph
    seed = VARIANTS[variant].c_desc + VARIANTS[variant].c3
    torch.manual_seed(seed)
    reference_extractor = Extractor(variant, weights="random", device="cpu", backend="torch",
                                    max_keypoints=512)
    references = [reference_extractor(image) for image in (rgb, gray)]
    assert min(len(reference) for reference in references) > 100
    for engine in INSTALLED:
        torch.manual_seed(seed)  # the same random network
        extractor = Extractor(variant, weights="random", backend=engine, max_keypoints=512)
        assert parameters_sha256(extractor.model) == parameters_sha256(reference_extractor.model)
        assert extractor.backend == engine and extractor.device.type == "cpu"
        for image, reference in zip((rgb, gray), references, strict=True):
            assert_same_features(reference, extractor(image), torch_logits(reference_extractor,
                                                                           image))


@needs_engines
@pytest.mark.parametrize("engine", INSTALLED)
def test_shipped_a48_equal_to_torch_with_subpixel_and_resize(engine):
    rgb = procedural_texture(300, 400, seed=21)
    settings = dict(max_keypoints=1024, subpixel=True, max_image_size=320)
    reference = Extractor("A48", device="cpu", backend="torch", **settings)
    extractor = Extractor("A48", backend=engine, **settings)
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    for image in (rgb, gray, gray.astype(np.uint16) * 257, gray.astype(np.float32) / 255):
        features = extractor(image)
        assert features.image_size == (300, 400)
        assert assert_same_features(reference(image), features) >= MIN_SHARED
    assert features.timings_ms["detect"] == 0.0  # one dense graph: in "backbone"
    assert set(features.timings_ms) == set(reference(rgb).timings_ms)


@needs_engines
@pytest.mark.parametrize("ablation", [{"predictor": "single"}, {"sampler": "shared"}])
def test_ablations_equal_to_torch(ablation):
    """The ablation switches change the head's shapes: the graphs (and their cache key) too."""
    image = procedural_texture(*SIZE, seed=8)
    torch.manual_seed(8)
    reference = Extractor("M64", weights="random", device="cpu", backend="torch", **ablation)
    for engine in INSTALLED:
        torch.manual_seed(8)
        extractor = Extractor("M64", weights="random", backend=engine, **ablation)
        assert_same_features(reference(image), extractor(image))


@needs_engines
@pytest.mark.parametrize("engine", INSTALLED)
def test_batch_and_empty_results(engine):
    extractor = Extractor("N64", weights="random", backend=engine, max_keypoints=256)
    images = torch.stack([image_to_tensor(procedural_texture(*SIZE, seed=s))[0]
                          for s in (4, 5)])
    batch = extractor.extract_tensor(images)
    for b, (keypoints, _, descriptors) in enumerate(batch):
        single = extractor.extract_tensor(images[b:b + 1])[0]
        torch.testing.assert_close(keypoints, single[0])
        torch.testing.assert_close(descriptors, single[2], rtol=0, atol=TOL)
    assert batch[0][2].shape == (len(batch[0][0]), 64)
    # ONNX Runtime's description graph was slower than the torch head: it uses the latter.
    assert RUNNERS[engine].describes == (engine == "openvino")
    none = Extractor("N64", weights="random", backend=engine, score_threshold=1e9)(
        procedural_texture(*SIZE, seed=4))
    assert len(none) == 0 and none.descriptors.shape == (0, 64)


@needs_engines
@pytest.mark.parametrize("engine", INSTALLED)
def test_the_selection_in_the_graph_follows_the_extractor(engine):
    """An engine whose dense graphs select the keypoints (ONNX Runtime) selects them for the
    extractor's max_keypoints and NMS radius, also when changed after construction; with a
    threshold; OpenVINO leaves the selection to torch."""
    image = procedural_texture(*SIZE, seed=12)
    torch.manual_seed(12)
    reference = Extractor("T64", weights="random", device="cpu", backend="torch")
    torch.manual_seed(12)
    extractor = Extractor("T64", weights="random", backend=engine)
    in_graph = RUNNERS[engine].selects_keypoints
    assert in_graph == (engine == "onnxruntime")
    logits = torch_logits(reference, image)
    top_percent = float(np.quantile(logits, 0.99))  # fewer pass than the 300 asked for
    for radius, count, threshold in ((1, 100, None), (3, 700, None), (0, 300, top_percent)):
        for extractor_ in (reference, extractor):
            extractor_.nms_radius, extractor_.max_keypoints = radius, count
            extractor_.score_threshold = threshold
        selection = extractor._engine.selection(SIZE, count, radius)
        assert selection == (Selection(count, radius) if in_graph else None)
        *_, top = extractor._dense(image_to_tensor(image))
        assert (top is None) == (not in_graph)
        assert_same_features(reference(image), extractor(image), logits)


@needs_engines
@pytest.mark.parametrize("engine", INSTALLED)
def test_uint8_frames_at_the_network_size_go_into_the_uint8_graphs(engine):
    """A uint8 frame at the network size is converted inside the graph (dense_rgb8 /
    dense_gray8); other images are converted (and resized) first, into dense / dense_gray."""
    extractor = Extractor("N64", weights="random", backend=engine)
    rgb = procedural_texture(*SIZE, seed=3)
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    for image, part in ((rgb, "dense_rgb8"), (gray, "dense_gray8"),
                        (gray.astype(np.uint16) * 257, "dense_gray"),
                        (cv2.resize(rgb, (SIZE[1] + 10, SIZE[0] + 5)), "dense")):
        extractor(image)
        runner = extractor._engine._runner(SIZE, extractor._engine.selection(SIZE, 1024, 2))
        assert set(runner._graphs) - {"describe"} == {part}
        runner._graphs.clear()  # reopened on the next use


def test_one_pass_conversion_equals_converting_step_by_step():
    """image_to_tensor's one pass gives the values of a float32 copy, a division and a
    transposed copy (the conversion before), bit for bit, for every accepted image type."""
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (40, 48, 3), dtype=np.uint8)
    rgb.flags.writeable = False  # a read-only message buffer
    want = torch.from_numpy(np.array(rgb, dtype=np.float32)) / 255.0
    assert torch.equal(image_to_tensor(rgb), want.permute(2, 0, 1)[None])
    wild = rng.normal(0.5, 1.0, (40, 48)).astype(np.float32)
    wild[3, 4] = np.nan
    for gray, scale in ((rgb[..., 0].copy(), 255.0), (rgb[..., 1].astype(np.uint16) * 257,
                                                       65535.0), (wild, 1.0)):
        want = torch.from_numpy(np.array(gray, dtype=np.float32)) / scale
        if scale == 1.0:
            want = torch.nan_to_num(want).clamp(0.0, 1.0)
        for channels in (1, 3):
            got = image_to_tensor(gray, gray_channels=channels)
            assert got.is_contiguous() and got.dtype == torch.float32
            assert torch.equal(got, want.expand(1, channels, *gray.shape)), (gray.dtype, channels)
    with pytest.raises(ValueError, match="RGB image must be uint8"):
        image_to_tensor(rgb.astype(np.float32))


@needs_engines
def test_graphs_are_cached_per_weights_and_size(engine_cache):
    engine = INSTALLED[0]
    image = procedural_texture(*SIZE, seed=6)
    first = Extractor("S64", backend=engine)
    first(image)
    assert first._engine.exported == [SIZE]
    folders = {p.name for p in engine_cache.iterdir() if not p.name.startswith(".")}
    assert any(name.startswith(f"S64_{SIZE[0]}x{SIZE[1]}_") for name in folders)
    restarted = Extractor("S64", backend=engine)  # a restart: nothing exported again
    restarted(image)
    assert restarted._engine.exported == []
    for other in INSTALLED[1:]:  # the same graphs, unless only one engine's select keypoints
        other_engine = Extractor("S64", backend=other)
        other_engine(image)
        differs = (other_engine._engine.selection(SIZE, 1024, 2)
                   != first._engine.selection(SIZE, 1024, 2))
        assert other_engine._engine.exported == ([SIZE] if differs else [])
    restarted(procedural_texture(96, 128, seed=6))  # a new network size: a new pair
    assert restarted._engine.exported == [(96, 128)]
    other_weights = Extractor("S64", weights="random", backend=engine)
    other_weights(image)
    assert other_weights._engine.exported == [SIZE]
    # A damaged graph is noticed by its sha256 and exported again.
    folder = next(p for p in engine_cache.iterdir() if p.name.startswith("S64_96x128_"))
    dense = next(folder.glob("*.dense.onnx"))
    dense.write_bytes(dense.read_bytes()[:100])
    again = Extractor("S64", backend=engine)
    again(procedural_texture(96, 128, seed=6))
    assert again._engine.exported == [(96, 128)]
    # A sidecar that does not say what the dense graphs include (format 1) is not used.
    sidecar_path = next(folder.glob("*.json"))
    sidecar = json.loads(sidecar_path.read_text())
    del sidecar["dense_graph_includes"]
    sidecar_path.write_text(json.dumps(sidecar))
    again = Extractor("S64", backend=engine)
    again(procedural_texture(96, 128, seed=6))
    assert again._engine.exported == [(96, 128)]
    assert not [p for p in engine_cache.iterdir() if p.name.startswith(".")]  # no staging left


@pytest.fixture
def fresh_export_digest():
    """export_code_sha256 is computed once per process: forget it around a test that changes
    what it hashes."""
    engines.export_code_sha256.cache_clear()
    yield
    engines.export_code_sha256.cache_clear()


def test_export_digest_follows_the_torch_version_and_the_traced_code(
        fresh_export_digest, monkeypatch, tmp_path):
    from importlib import metadata

    import clidd_ros

    real = engines.export_code_sha256()
    assert real == engines.export_code_sha256() and len(real) == 64
    real_version = metadata.version
    monkeypatch.setattr(metadata, "version", lambda name: "9.9.9" if name == "torch"
                        else real_version(name))
    engines.export_code_sha256.cache_clear()
    assert engines.export_code_sha256() != real  # another torch traces other graphs
    monkeypatch.setattr(metadata, "version", real_version)
    for source in engines.EXPORT_SOURCES:  # an edit to any traced file changes it
        package = tmp_path / source.replace("/", "_")
        for name in engines.EXPORT_SOURCES:
            (package / name).parent.mkdir(parents=True, exist_ok=True)
            (package / name).write_bytes((Path(clidd_ros.__file__).parent / name).read_bytes())
        monkeypatch.setattr(engines, "_PACKAGE", package)
        engines.export_code_sha256.cache_clear()
        assert engines.export_code_sha256() == real
        (package / source).write_text((package / source).read_text() + "\n# edited\n")
        engines.export_code_sha256.cache_clear()
        assert engines.export_code_sha256() != real, source


def test_graphs_of_other_export_code_are_exported_again(tmp_path, monkeypatch):
    import clidd_ros.engines.export as export_module

    model = Extractor("A48", weights="random", device="cpu", backend="torch").model
    paths, exported = cache_module.cached_graphs(model, (64, 64), root=tmp_path)
    assert exported and cache_module.cached_graphs(model, (64, 64), root=tmp_path)[1] is False
    sidecar = json.loads(paths["sidecar"].read_text())
    assert sidecar["export_code_sha256"] == engines.export_code_sha256()
    assert paths["dense"].parent.name.endswith(f"_x{engines.export_code_sha256()[:12]}")
    for module in (cache_module, export_module):  # as after an upgrade of torch or our code
        monkeypatch.setattr(module, "export_code_sha256", lambda: "e" * 64)
    again, exported = cache_module.cached_graphs(model, (64, 64), root=tmp_path)
    assert exported and again["dense"].parent != paths["dense"].parent
    assert json.loads(again["sidecar"].read_text())["export_code_sha256"] == "e" * 64
    assert cache_module.cached_graphs(model, (64, 64), root=tmp_path)[1] is False


def test_concurrent_export_keeps_the_first_one(tmp_path, monkeypatch):
    """Two processes exporting the same graphs: the one renamed into place first stays."""
    model = Extractor("A48", weights="random", device="cpu", backend="torch").model
    real_export = cache_module.export_onnx
    winner = {}
    selection = Selection(100, 2)

    def export_while_another_process_wins(model, net_size, folder, prefix, **kwargs):
        if not winner:  # the other process: exports into the final folder meanwhile
            winner["started"] = True
            winner["paths"], _ = cache_module.cached_graphs(model, net_size, selection,
                                                            root=tmp_path)
            winner["mtime"] = winner["paths"]["dense"].stat().st_mtime_ns
        return real_export(model, net_size, folder, prefix, **kwargs)

    monkeypatch.setattr(cache_module, "export_onnx", export_while_another_process_wins)
    paths, exported = cache_module.cached_graphs(model, (64, 64), selection, root=tmp_path)
    assert exported and paths == winner["paths"]
    assert paths["dense"].stat().st_mtime_ns == winner["mtime"]
    assert [p.name for p in tmp_path.iterdir()] == [paths["dense"].parent.name]


def test_cache_folder_follows_the_user_cache_convention(monkeypatch, tmp_path):
    monkeypatch.delenv(CACHE_ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert cache_dir() == tmp_path / "clidd_ros" / "engines"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_dir() == tmp_path / "home" / ".cache" / "clidd_ros" / "engines"
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "mine"))
    assert cache_dir() == tmp_path / "mine"


def test_missing_engine_is_a_clear_error(monkeypatch):
    monkeypatch.setattr(backends, "engine_installed", lambda name: False)
    for engine in backends.ENGINES:
        assert engine in BACKENDS
        with pytest.raises(EngineUnavailable, match=r"pip install \.\[engines\]"):
            Extractor("A48", weights="random", backend=engine)
    # auto and torch do not need them.
    assert Extractor("A48", weights="random", device="cpu").backend == "torch"


def test_the_shipped_config_names_every_backend():
    """config/extractor.yaml, the file users copy, lists every backend in its comment."""
    lines = (Path(__file__).parents[1] / "config" / "extractor.yaml").read_text().splitlines()
    at = next(i for i, line in enumerate(lines) if line.strip().startswith("backend:"))
    comment = []
    for line in reversed(lines[:at]):
        if not line.strip().startswith("#"):
            break
        comment.append(line)
    words = set(" ".join(comment).replace(",", " ").replace(":", " ").split())
    assert set(BACKENDS) <= words, set(BACKENDS) - words


def test_engines_run_on_the_cpu_only():
    with pytest.raises(EngineUnavailable, match="runs on the CPU"):
        resolve_backend("openvino", torch.device("cuda"))
    with pytest.raises(ValueError, match="backend must be one of"):
        resolve_backend("tensorrt", torch.device("cpu"))


def test_torch_backend_imports_no_engine():
    """The package works without the engines: the torch path never imports them."""
    code = ("import sys, numpy as np; from clidd_ros import Extractor; "
            "f = Extractor('A48', weights='random', device='cpu')(np.zeros((64, 64), np.uint8)); "
            "print(sorted(m for m in ('onnx', 'onnxruntime', 'openvino') if m in sys.modules))")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         timeout=120, check=True).stdout
    assert out.strip() == "[]"


@needs_engines
def test_the_per_frame_pipeline_accepts_every_engine():
    """The nodes and `clidd-bag process` build their Extractor from ExtractorSettings."""
    from clidd_ros.pipeline import ExtractorSettings, FeaturePipeline

    assert "not one of" in ExtractorSettings(backend="tensorrt").problem()
    for engine in INSTALLED:
        settings = ExtractorSettings(backend=engine, weights="random")
        assert settings.problem() is None
        assert FeaturePipeline(settings).extractor.backend == engine
