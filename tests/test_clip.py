"""The CLIP towers, their converter, the tokenizer and the safetensors reader, against
open_clip_torch (random weights of a small CLIP; the architecture is read off the state dict,
so ViT-B/16 loads by the same code) and the safetensors package."""
import random
import string
import warnings

import numpy as np
import pytest

torch = pytest.importorskip("torch")
open_clip = pytest.importorskip("open_clip")

from largead_jax.models import clip as C  # noqa: E402
from largead_jax.models.clip_tokenizer import ClipTokenizer  # noqa: E402


def _small_clip(quick: bool):
    from open_clip.model import CLIP, CLIPTextCfg, CLIPVisionCfg

    torch.manual_seed(0)
    return CLIP(embed_dim=32, vision_cfg=CLIPVisionCfg(layers=2, width=128, patch_size=16, image_size=64),
                text_cfg=CLIPTextCfg(context_length=77, vocab_size=49408, width=128, heads=2, layers=2),
                quick_gelu=quick).eval()


def _torch_image(img):
    x = torch.tensor(img).float().permute(0, 3, 1, 2)
    return (x - torch.tensor(C.CLIP_MEAN)[:, None, None]) / torch.tensor(C.CLIP_STD)[:, None, None]


def _maskclip_reference(m, img):
    """MaskCLIP's dense features composed from open_clip's own modules: bicubic position grid,
    the last block's value path (out-projected, residual and MLP kept), ln_post, proj."""
    import torch.nn.functional as F

    v = m.visual
    with torch.no_grad():
        t = v.conv1(_torch_image(img))
        B, W, gh, gw = t.shape
        t = torch.cat([v.class_embedding.expand(B, 1, -1), t.reshape(B, W, -1).permute(0, 2, 1)], 1)
        pos = v.positional_embedding
        g = int(round((pos.shape[0] - 1) ** 0.5))
        grid = F.interpolate(pos[1:].reshape(1, g, g, -1).permute(0, 3, 1, 2), size=(gh, gw), mode="bicubic",
                             align_corners=False)
        t = v.ln_pre(t + torch.cat([pos[:1], grid.permute(0, 2, 3, 1).reshape(gh * gw, -1)], 0))
        for blk in v.transformer.resblocks[:-1]:
            t = blk(t)
        last = v.transformer.resblocks[-1]
        y, d = last.ln_1(t), t.shape[-1]
        t = t + last.attn.out_proj(F.linear(y, last.attn.in_proj_weight[2 * d:], last.attn.in_proj_bias[2 * d:]))
        t = t + last.mlp(last.ln_2(t))
        return (v.ln_post(t[:, 1:]) @ v.proj).reshape(B, gh, gw, -1).numpy()


def _close(ours, ref, rel=1e-4):
    assert ours.shape == ref.shape
    assert np.abs(np.asarray(ours) - ref).max() <= rel * np.abs(ref).max()


@pytest.mark.parametrize("quick", [True, False], ids=["quick_gelu", "gelu"])
def test_converted_towers_match_open_clip(quick):
    m = _small_clip(quick)
    vis, txt, vv, tv = C.convert_state_dict({k: v.numpy() for k, v in m.state_dict().items()})
    assert (vis.width, vis.layers, vis.patch, vis.grid, vis.embed) == (128, 2, 16, 4, 32)
    assert (txt.width, txt.layers, txt.context, txt.vocab) == (128, 2, 77, 49408)
    act = "quick_gelu" if quick else "gelu"
    img = np.random.default_rng(0).integers(0, 256, (2, 64, 64, 3)).astype(np.uint8)
    with torch.no_grad():
        _close(C.ClipVisual(vis, act, pooled=True).apply(vv, img), m.encode_image(_torch_image(img)).numpy())
    wide = np.random.default_rng(1).integers(0, 256, (1, 48, 80, 3)).astype(np.uint8)  # a 3 x 5 token grid
    _close(C.ClipVisual(vis, act).apply(vv, wide), _maskclip_reference(m, wide))
    tok = ClipTokenizer()
    prompts = ["a car in a scene", "a traffic sign in a scene", "a " + "very " * 80 + "long prompt"]
    with torch.no_grad():
        ref = m.encode_text(torch.tensor(tok(prompts)).long()).numpy()
    _close(C.ClipText(txt, act).apply(tv, tok(prompts)), ref)


def test_dense_features_need_patch_multiples_and_clip_weights_are_checked(tmp_path):
    m = _small_clip(True)
    sd = {k: v.numpy() for k, v in m.state_dict().items()}
    vis, _, vv, _ = C.convert_state_dict(sd)
    with pytest.raises(ValueError, match="divisible by 16, got 50x64"):
        C.ClipVisual(vis).apply(vv, np.zeros((1, 50, 64, 3), np.uint8))
    with pytest.raises(C.ClipWeightsError, match="ResNet CLIP"):
        C.convert_state_dict({"visual.layer1.0.conv1.weight": np.zeros(1)}, "rn50.pt")
    del sd["visual.transformer.resblocks.1.mlp.c_fc.bias"]
    with pytest.raises(C.ClipWeightsError, match=r"resblocks\.1\. lacks 'visual.transformer.resblocks.1.mlp.c_fc.bias'"):
        C.convert_state_dict(sd)
    with pytest.raises(C.ClipWeightsError, match="no such CLIP checkpoint file"):
        C.load_clip(tmp_path / "missing.pt")
    with pytest.raises(C.ClipWeightsError, match="activation 'relu'"):
        C.load_clip(tmp_path / "missing.pt", "relu")


def test_checkpoint_files_load_as_teachers(tmp_path):
    """A torch .pt (open_clip training checkpoints wrap the state dict, keys prefixed 'module.')
    and a .safetensors file give the same towers; the registry serves them as a pretraining teacher."""
    from safetensors.numpy import save_file

    from largead_jax.models.teachers import build_teacher, teacher_stride

    m = _small_clip(True)
    sd = m.state_dict()
    torch.save({"epoch": 3, "state_dict": {f"module.{k}": v for k, v in sd.items()}}, tmp_path / "ck.pt")
    save_file({k: v.numpy().copy() for k, v in sd.items()}, str(tmp_path / "ck.safetensors"))
    img = np.random.default_rng(2).integers(0, 256, (1, 32, 48, 3)).astype(np.uint8)
    a, b = C.load_clip(tmp_path / "ck.pt"), C.load_clip(tmp_path / "ck.safetensors")
    fa, fb = a.visual.apply(a.visual_vars, img), b.visual.apply(b.visual_vars, img)
    np.testing.assert_array_equal(np.asarray(fa), np.asarray(fb))
    module, variables, channels, stride = build_teacher("clip_vitb16", str(tmp_path / "ck.safetensors"))
    assert (channels, stride, teacher_stride("clip_vitb16")) == (32, 16, 16)
    np.testing.assert_array_equal(np.asarray(module.apply(variables, img)), np.asarray(fa))


def test_safetensors_reader_matches_the_package_and_refuses_bad_files(tmp_path):
    from safetensors.numpy import save_file

    from largead_jax.models.safetensors_file import SafetensorsError, read_safetensors

    arrays = {"a": np.arange(12, dtype=np.float32).reshape(3, 4), "b": np.array([1, -2], np.int64),
              "h": np.ones((2, 2), np.float16), "s": np.array(3.5, np.float32)}
    p = tmp_path / "x.safetensors"
    save_file(arrays, str(p), metadata={"format": "np"})
    got = read_safetensors(p)
    assert set(got) == set(arrays)
    for k in arrays:
        assert got[k].dtype == arrays[k].dtype and got[k].shape == arrays[k].shape
        np.testing.assert_array_equal(got[k], arrays[k])
    data = p.read_bytes()
    (tmp_path / "cut.safetensors").write_bytes(data[:-8])
    with pytest.raises(SafetensorsError, match=r"cut\.safetensors: tensor .* needs \d+ inside the \d+ data bytes"):
        read_safetensors(tmp_path / "cut.safetensors")
    (tmp_path / "huge.safetensors").write_bytes((10 ** 9).to_bytes(8, "little") + data[8:])
    with pytest.raises(SafetensorsError, match=r"huge\.safetensors: header claims 1000000000 bytes"):
        read_safetensors(tmp_path / "huge.safetensors")
    (tmp_path / "short.safetensors").write_bytes(b"\x01\x02")
    with pytest.raises(SafetensorsError, match="too short"):
        read_safetensors(tmp_path / "short.safetensors")


def test_tokenizer_matches_open_clip_on_prompts_and_random_strings():
    from largead_jax.data.synthetic.classes import CLASS_NAMES
    from largead_jax.downstream.language_teacher import prompts

    tok, ref = ClipTokenizer(), open_clip.get_tokenizer("ViT-B-16")
    rng = random.Random(0)
    alphabet = string.ascii_letters + string.digits + string.punctuation + "  \t\néàüßçñ中文日本語€½²—’“”"
    texts = prompts(CLASS_NAMES[1:], "a {} in a scene") + ["it's 3.14 o'clock", "&amp;lt;b&amp;gt; HTML", "x" * 200]
    texts += ["".join(rng.choice(alphabet) for _ in range(rng.randint(0, 60))) for _ in range(300)]
    np.testing.assert_array_equal(tok(texts), ref(texts).numpy())
    assert tok("a car")[0, :4].tolist() == [tok.sot, tok.encoder["a</w>"], tok.encoder["car</w>"], tok.eot]


def test_tokenizer_names_a_bad_vocabulary(tmp_path):
    from largead_jax.models.clip_tokenizer import TokenizerError

    (tmp_path / "v.txt.gz").write_bytes(b"not gzip")
    with pytest.raises(TokenizerError, match=r"v\.txt\.gz: not a readable gzipped BPE vocabulary"):
        ClipTokenizer(tmp_path / "v.txt.gz")


def test_torchscript_archives_are_read_without_running_them(tmp_path):
    """OpenAI's CLIP files are TorchScript archives (torch.jit.save): torch.load(weights_only=True)
    refuses them, the project's reader takes the module's tensors (its code is never read) and
    gives torch.jit.load's state_dict."""
    from largead_jax.models.torch_checkpoint import load_state_dict

    m = _small_clip(True)
    with warnings.catch_warnings():  # torch deprecates torch.jit, but OpenAI's files are such archives
        warnings.simplefilter("ignore")
        traced = torch.jit.trace_module(m, {"encode_image": torch.zeros(1, 3, 64, 64)}, strict=False)
        traced.save(str(tmp_path / "ViT-tiny.pt"))
        want = torch.jit.load(str(tmp_path / "ViT-tiny.pt")).state_dict()
    got = load_state_dict(tmp_path / "ViT-tiny.pt")
    assert set(got) == set(want)
    for k in want:
        np.testing.assert_array_equal(got[k], want[k].numpy())
    clip = C.load_clip(tmp_path / "ViT-tiny.pt")
    img = np.random.default_rng(3).integers(0, 256, (1, 64, 64, 3)).astype(np.uint8)
    pooled = C.ClipVisual(clip.visual.arch, "quick_gelu", pooled=True).apply(clip.visual_vars, img)
    with torch.no_grad():
        _close(pooled, m.encode_image(_torch_image(img)).numpy())


@pytest.mark.slow
def test_vit_b16_at_full_size_matches_open_clip():
    """ViT-B/16 itself (open_clip's architecture, random weights): the arch read off the state
    dict is CLIP_VITB16's, and the dense and text towers match at 1e-4 of scale."""
    from largead_jax.models.teachers import CLIP_VITB16

    torch.manual_seed(0)
    m = open_clip.create_model("ViT-B-16-quickgelu", pretrained=None).eval()
    vis, txt, vv, tv = C.convert_state_dict({k: v.numpy() for k, v in m.state_dict().items()})
    assert vis == CLIP_VITB16 and (txt.width, txt.layers, txt.embed) == (512, 12, 512)
    img = np.random.default_rng(0).integers(0, 256, (1, 224, 224, 3)).astype(np.uint8)
    with torch.no_grad():
        _close(C.ClipVisual(vis, "quick_gelu", pooled=True).apply(vv, img), m.encode_image(_torch_image(img)).numpy())
    wide = np.random.default_rng(1).integers(0, 256, (1, 160, 288, 3)).astype(np.uint8)
    _close(C.ClipVisual(vis, "quick_gelu").apply(vv, wide), _maskclip_reference(m, wide))
    tok = ClipTokenizer()
    prompts = ["a car in a scene", "a driveable surface in a scene"]
    with torch.no_grad():
        _close(C.ClipText(txt, "quick_gelu").apply(tv, tok(prompts)), m.encode_text(torch.tensor(tok(prompts)).long()).numpy())
