import tempfile

import cv2
import jax.numpy as jnp
import numpy as np
import pytest
from skimage import data

from largead_jax.models.efficientnet_lite import EfficientNetLite0, convert_state_dict, default_weights_path
from largead_jax.models.torch_checkpoint import TorchCheckpointError, load_state_dict

torch = pytest.importorskip("torch")


def test_checkpoint_reader_without_torch_matches_torch_load():
    path = default_weights_path()  # legacy (non-zip) format
    a, b = load_state_dict(path, prefer_torch=False), load_state_dict(path)
    assert set(a) == set(b) and all(np.array_equal(a[k], b[k]) for k in a)
    sd = {"w": torch.randn(3, 4).t(), "i": torch.arange(5), "h": torch.randn(2).half()}
    with tempfile.NamedTemporaryFile(suffix=".pt") as f:
        torch.save(sd, f.name)  # zip format, with a non-contiguous tensor
        c = load_state_dict(f.name, prefer_torch=False)
    for k in sd:
        np.testing.assert_array_equal(c[k], sd[k].numpy())


def test_checkpoint_reader_refuses_arbitrary_pickles(tmp_path):
    import pickle

    p = tmp_path / "evil.pt"
    p.write_bytes(pickle.dumps({"x": np.ones(2)}))
    with pytest.raises(TorchCheckpointError, match="evil.pt"):
        load_state_dict(p, prefer_torch=False)


def test_efficientnet_lite0_equals_torch_with_random_weights():
    from efficientnet_lite_pytorch import EfficientNet

    torch.manual_seed(0)
    tm = EfficientNet.from_name("efficientnet-lite0", image_size=(120, 200)).eval()
    for mod in tm.modules():  # non-trivial batch-norm statistics
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.running_mean.uniform_(-0.5, 0.5)
            mod.running_var.uniform_(0.5, 1.5)
            mod.weight.data.uniform_(0.5, 1.5)
            mod.bias.data.uniform_(-0.2, 0.2)
    variables = convert_state_dict({k: v.numpy() for k, v in tm.state_dict().items()})
    x = np.random.default_rng(0).uniform(0, 255, (2, 120, 200, 3)).astype(np.float32)
    norm = (x - np.array([0.485, 0.456, 0.406]) * 255) / (np.array([0.229, 0.224, 0.225]) * 255)
    with torch.no_grad():
        ref = tm(torch.from_numpy(norm.astype(np.float32)).permute(0, 3, 1, 2)).numpy()
        feats = tm.extract_features(torch.from_numpy(norm.astype(np.float32)).permute(0, 3, 1, 2)).numpy()
    np.testing.assert_allclose(EfficientNetLite0().apply(variables, x, logits=True), ref, atol=1e-4)
    np.testing.assert_allclose(EfficientNetLite0(endpoint="head").apply(variables, x),
                               feats.transpose(0, 2, 3, 1), atol=1e-4)


def test_efficientnet_lite0_real_weights_recognise_images():
    variables = convert_state_dict(load_state_dict(default_weights_path(), prefer_torch=False))
    m = EfficientNetLite0()
    for image, cls in ((data.chelsea(), 285), (data.coffee(), 967)):  # Egyptian cat, espresso
        x = cv2.resize(image, (224, 224), interpolation=cv2.INTER_AREA)[None]
        assert int(jnp.argmax(m.apply(variables, x, logits=True))) == cls
    f = m.apply(variables, np.zeros((1, 160, 288, 3), np.uint8))
    assert f.shape == (1, 10, 18, 112)  # stage5: stride 16, 112 channels


def test_converter_rejects_other_state_dicts():
    with pytest.raises(ValueError, match="not EfficientNet-Lite0"):
        convert_state_dict({"conv1.weight": np.zeros((1, 1, 1, 1))})


def _randomise_bn(model):
    for mod in model.modules():
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.running_mean.uniform_(-0.5, 0.5)
            mod.running_var.uniform_(0.5, 1.5)
            mod.weight.data.uniform_(0.5, 1.5)
            mod.bias.data.uniform_(-0.2, 0.2)


def _norm(x):
    n = (x - np.array([0.485, 0.456, 0.406]) * 255) / (np.array([0.229, 0.224, 0.225]) * 255)
    return torch.from_numpy(n.astype(np.float32)).permute(0, 3, 1, 2)


def _close_to_scale(out, ref, tol=1e-4):
    out, ref = np.asarray(out), np.asarray(ref)
    assert out.shape == ref.shape
    err = np.abs(out - ref).max() / max(1.0, np.abs(ref).max())
    assert err < tol, f"max error {err:.2e} of the output scale"


def test_resnet50_converter_equals_torchvision(tmp_path):
    torchvision = pytest.importorskip("torchvision")
    from largead_jax.models.resnet import ResNet50
    from largead_jax.models.teachers import build_teacher

    torch.manual_seed(0)
    tm = torchvision.models.resnet50().eval()
    _randomise_bn(tm)
    path = tmp_path / "resnet50.pth"
    torch.save(tm.state_dict(), path)  # an "official" checkpoint file on local disk
    module, variables, channels, stride = build_teacher("resnet50", str(path), "layer3")
    x = np.random.default_rng(0).uniform(0, 255, (2, 96, 128, 3)).astype(np.float32)
    with torch.no_grad():
        ref = tm(_norm(x)).numpy()
        feats = torch.nn.Sequential(tm.conv1, tm.bn1, tm.relu, tm.maxpool, tm.layer1, tm.layer2, tm.layer3)(_norm(x))
    # 50 layers of float32 convs (XLA vs oneDNN) differ in rounding: equal within 1e-4 of the
    # output's scale
    _close_to_scale(ResNet50().apply(variables, x, logits=True), ref)
    _close_to_scale(module.apply(variables, x), feats.numpy().transpose(0, 2, 3, 1))
    assert (channels, stride) == (1024, 16)


@pytest.mark.parametrize("arch", ["vits14", "vitb14", pytest.param("vitl14", marks=pytest.mark.slow)])
def test_dinov2_converter_equals_official_model(arch, tmp_path):
    pytest.importorskip("dinov2")
    from dinov2.models import vision_transformer as dv

    from largead_jax.models.teachers import build_teacher

    torch.manual_seed(0)
    ctor = {"vits14": dv.vit_small, "vitb14": dv.vit_base, "vitl14": dv.vit_large}[arch]
    tm = ctor(patch_size=14, img_size=518, init_values=1.0, block_chunks=0).eval()
    with torch.no_grad():
        for n, p in tm.named_parameters():  # make LayerScale, norms and embeddings non-trivial
            if "ls" in n or "norm" in n:
                p.uniform_(0.5, 1.5)
            if "pos_embed" in n or "cls_token" in n:
                p.normal_(0, 0.5)
    path = tmp_path / f"dinov2_{arch}.pth"
    torch.save(tm.state_dict(), path)
    module, variables, channels, stride = build_teacher(f"dinov2_{arch}", str(path))
    for h, w in ((112, 112), (70, 112)):  # square and rectangular: position embeddings resized
        x = np.random.default_rng(0).uniform(0, 255, (1, h, w, 3)).astype(np.float32)
        with torch.no_grad():
            ref = tm.forward_features(_norm(x))["x_norm_patchtokens"].numpy()
        out = np.asarray(module.apply(variables, x)).reshape(1, -1, channels)
        np.testing.assert_allclose(out, ref, atol=1e-4, rtol=1e-4)
    assert stride == 14


def test_teachers_without_local_weights_say_so():
    from largead_jax.models.teachers import build_teacher

    with pytest.raises(ValueError, match="local path"):
        build_teacher("resnet50", "default")
    with pytest.raises(ValueError, match="unknown teacher"):
        build_teacher("vgg16")
