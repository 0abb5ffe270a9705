"""Text encoders: real MiniLM embeddings, caching, templates, and CLIP's text tower loading."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from perception.text import (
    FREE_SPACE_INDICES,
    FREE_SPACE_PROMPTS,
    PROMPT_TEMPLATES,
    ClipTextEncoder,
    MiniLMEncoder,
    TextEncoder,
    TextEncoderConfig,
    embed_vocabulary,
    load_text_encoder,
)

torch.set_num_threads(1)

TINY_CLIP = {
    "embed_dim": 32,
    "vision_cfg": {"image_size": 32, "layers": 1, "width": 32, "patch_size": 16, "head_width": 16},
    "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 32, "heads": 2, "layers": 1},
}


@pytest.fixture(scope="module")
def minilm() -> MiniLMEncoder:
    enc = load_text_encoder()
    assert isinstance(enc, MiniLMEncoder)
    return enc


def _cos(a: np.ndarray, b: np.ndarray) -> float:
    return float(a @ b)


def test_minilm_is_a_unit_norm_384d_encoder(minilm: MiniLMEncoder) -> None:
    assert isinstance(minilm, TextEncoder)
    emb = minilm.encode(["door", "a red door", "walkway"])
    assert emb.shape == (3, 384) and emb.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(emb, axis=1), 1.0, atol=1e-5)
    assert minilm.encode([]).shape == (0, 384)
    with pytest.raises(TypeError):
        minilm.encode("door")


def test_minilm_semantics_are_real(minilm: MiniLMEncoder) -> None:
    door, entrance, tree = minilm.encode(["door", "entrance", "tree"])
    assert _cos(door, entrance) > _cos(door, tree) + 0.1
    sidewalk, pavement, sky = minilm.encode(["sidewalk", "pavement", "sky"])
    assert _cos(sidewalk, pavement) > _cos(sidewalk, sky)
    walkway, footpath, building = minilm.encode(["walkway", "footpath", "building"])
    assert _cos(walkway, footpath) > _cos(walkway, building)


def test_cache_avoids_re_encoding_and_returns_same_rows(minilm: MiniLMEncoder) -> None:
    first = minilm.encode(["bollard", "bench", "bollard"])
    np.testing.assert_array_equal(first[0], first[2])
    n = minilm.n_encoded
    again = minilm.encode(["bench", "bollard"])
    assert minilm.n_encoded == n
    np.testing.assert_array_equal(again[0], first[1])
    assert load_text_encoder() is minilm  # one shared model per config


def test_embed_vocabulary_averages_templates(minilm: MiniLMEncoder) -> None:
    names = ["door", "tree"]
    vocab = embed_vocabulary(minilm, names)
    assert vocab.shape == (2, 384)
    np.testing.assert_allclose(np.linalg.norm(vocab, axis=1), 1.0, atol=1e-5)
    prompts = minilm.encode([t.format("door") for t in PROMPT_TEMPLATES])
    expect = prompts.mean(0) / np.linalg.norm(prompts.mean(0))
    np.testing.assert_allclose(vocab[0], expect, atol=1e-5)
    single = embed_vocabulary(minilm, names, templates=("{}",))
    np.testing.assert_allclose(single, minilm.encode(names), atol=1e-6)
    # the template-averaged vocabulary still separates the zero-shot synonym
    ent = embed_vocabulary(minilm, ["entrance"])[0]
    assert ent @ vocab[0] > ent @ vocab[1]


def test_free_space_prompts() -> None:
    assert FREE_SPACE_PROMPTS[:2] == ["walkway", "road"]
    assert FREE_SPACE_INDICES == (0, 1)
    assert "curb line" in FREE_SPACE_PROMPTS


def test_clip_text_tower_loads_from_checkpoint(tmp_path, monkeypatch) -> None:
    import open_clip

    cfg_path = tmp_path / "tiny-clip-test.json"
    cfg_path.write_text(json.dumps(TINY_CLIP))
    open_clip.add_model_config(cfg_path)
    torch.manual_seed(0)
    model = open_clip.create_model("tiny-clip-test", pretrained=None)
    ckpt = tmp_path / "tiny.pt"
    torch.save({"state_dict": {"module." + k: v for k, v in model.state_dict().items()}}, ckpt)

    enc = load_text_encoder(
        TextEncoderConfig(clip_checkpoint_path=str(ckpt), clip_model_name="tiny-clip-test")
    )
    assert isinstance(enc, ClipTextEncoder) and enc.dim == 32
    emb = enc.encode(["door", "tree"])
    assert emb.shape == (2, 32)
    np.testing.assert_allclose(np.linalg.norm(emb, axis=1), 1.0, atol=1e-5)
    tok = open_clip.get_tokenizer("tiny-clip-test")(["door"])
    with torch.no_grad():
        ref = model.encode_text(tok, normalize=True)[0].numpy()
    np.testing.assert_allclose(emb[0], ref, atol=1e-5)

    bad = tmp_path / "bad.pt"
    torch.save({"nope": torch.zeros(1)}, bad)
    with pytest.raises(ValueError, match=r"bad\.pt"):
        ClipTextEncoder(bad, "tiny-clip-test")
    with pytest.raises(FileNotFoundError):
        ClipTextEncoder(tmp_path / "missing.pt", "tiny-clip-test")
