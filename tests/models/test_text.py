"""Text encoders: real MiniLM offline; CLIP and T5 code paths on tiny random models; the cache."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from vidman.models.text import TextConfig, TextEmbeddingCache, TextEncoder

WORDS = "pick place the red block in bin open drawer close door push button press puck".split()


def _tokenizer(eos: bool):
    from tokenizers import Tokenizer, models, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast

    vocab = {"<pad>": 0, "<unk>": 1, "<bos>": 2, "<eos>": 3, **{w: i + 4 for i, w in enumerate(WORDS)}}
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    if eos:
        tok.post_processor = processors.TemplateProcessing(single="<bos> $A <eos>", special_tokens=[("<bos>", 2), ("<eos>", 3)])
    return PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>", unk_token="<unk>", bos_token="<bos>", eos_token="<eos>")


@pytest.fixture(scope="module")
def clip_dir(tmp_path_factory):
    from transformers import CLIPTextConfig, CLIPTextModelWithProjection

    d = tmp_path_factory.mktemp("clip")
    torch.manual_seed(0)
    cfg = CLIPTextConfig(vocab_size=32, hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=4,
                         max_position_embeddings=16, projection_dim=24, pad_token_id=0, bos_token_id=2, eos_token_id=3)
    CLIPTextModelWithProjection(cfg).save_pretrained(d)
    _tokenizer(eos=True).save_pretrained(d)
    return d


@pytest.fixture(scope="module")
def t5_dir(tmp_path_factory):
    from transformers import T5Config, T5EncoderModel

    d = tmp_path_factory.mktemp("t5")
    torch.manual_seed(0)
    cfg = T5Config(vocab_size=32, d_model=32, d_kv=8, d_ff=64, num_layers=2, num_heads=4, pad_token_id=0, eos_token_id=3)
    T5EncoderModel(cfg).save_pretrained(d)
    _tokenizer(eos=True).save_pretrained(d)
    return d


@pytest.fixture(scope="module")
def minilm():
    return TextEncoder(TextConfig(encoder="minilm"))


def test_minilm_offline_paraphrase_similarity(minilm):
    assert minilm.dim == 384 and minilm.tokens == 1
    emb, mask = minilm.encode(["pick up the red block", "grasp the red cube", "open the drawer"])
    assert emb.shape == (3, 1, 384) and emb.dtype == torch.float32 and mask.all()
    e = emb[:, 0]
    torch.testing.assert_close(e.norm(dim=-1), torch.ones(3))
    sim = lambda a, b: F.cosine_similarity(e[a], e[b], dim=0).item()  # noqa: E731
    assert sim(0, 1) > sim(0, 2) + 0.1


def test_minilm_per_token(minilm):
    enc = TextEncoder(TextConfig(encoder="minilm", pooled=False, max_length=12))
    emb, mask = enc.encode(["open the drawer", "pick up the red block and place it in the bin"])
    assert emb.shape == (2, 12, 384) and enc.tokens == 12
    assert mask[0].sum() == 5 and mask[1].sum() == 12  # [CLS] open the drawer [SEP]; truncated
    assert (emb[0, ~mask[0]] == 0).all()
    assert minilm.identity != enc.identity


def test_clip_pooled_and_tokens(clip_dir):
    enc = TextEncoder(TextConfig(encoder="clip", path=str(clip_dir), max_length=10))
    emb, mask = enc.encode(["pick the red block", "open drawer"])
    assert enc.dim == 24 and emb.shape == (2, 1, 24) and mask.shape == (2, 1)
    torch.testing.assert_close(emb[:, 0].norm(dim=-1), torch.ones(2))
    # pooled = projected eos-token state, as CLIPTextModelWithProjection.text_embeds
    ids = enc.tokenizer(["open drawer"], return_tensors="pt")
    ref = F.normalize(enc.model(**ids).text_embeds, dim=-1)
    torch.testing.assert_close(emb[1], ref, rtol=1e-4, atol=1e-5)
    tok = TextEncoder(TextConfig(encoder="clip", path=str(clip_dir), max_length=10, pooled=False))
    emb, mask = tok.encode(["pick the red block", "open drawer"])
    assert tok.dim == 32 and emb.shape == (2, 10, 32) and mask.sum(1).tolist() == [6, 4]


def test_t5_tokens(t5_dir):
    enc = TextEncoder(TextConfig(encoder="t5", path=str(t5_dir), max_length=8, pooled=False))
    emb, mask = enc.encode(["push the puck", "press button"])
    assert enc.dim == 32 and enc.tokens == 8
    assert emb.shape == (2, 8, 32) and mask.sum(1).tolist() == [5, 4]
    assert torch.isfinite(emb).all() and emb[0, :5].abs().sum() > 0


def test_missing_encoder_raises_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="cannot load clip text encoder"):
        TextEncoder(TextConfig(encoder="clip", path=str(tmp_path / "nope")))
    with pytest.raises(ValueError, match="encoder must be one of"):
        TextConfig(encoder="bert")


def test_cache_round_trip(tmp_path, clip_dir):
    enc = TextEncoder(TextConfig(encoder="clip", path=str(clip_dir), max_length=10))
    cache = TextEmbeddingCache(enc)
    texts = ["open drawer", "push the puck", "open drawer"]
    emb, mask = cache.get(texts)
    assert len(cache) == 2 and emb.shape == (3, 1, 24)
    torch.testing.assert_close(emb[0], emb[2])
    path = cache.save(tmp_path / "text_cache")
    assert path.suffix == ".safetensors" and path.with_suffix(".json").is_file()
    loaded = TextEmbeddingCache.load(path)  # no encoder: only cached instructions
    emb2, mask2 = loaded.get(texts)
    torch.testing.assert_close(emb2, emb)
    assert torch.equal(mask2, mask) and loaded.identity == enc.identity
    with pytest.raises(KeyError, match="close door"):
        loaded.get(["close door"])
    other = TextEncoder(TextConfig(encoder="clip", path=str(clip_dir), max_length=10, pooled=False))
    with pytest.raises(ValueError, match="was computed with text encoder"):
        TextEmbeddingCache.load(path, encoder=other)
    with_enc = TextEmbeddingCache.load(path, encoder=enc)
    assert with_enc.get(["close door"])[0].shape == (1, 1, 24) and len(with_enc) == 3


def test_instruction_cache_bounds_length_and_size(minilm):
    import time

    from vidman.models.text import InstructionCache

    known = {"pick the red block": "kept"}
    cache = InstructionCache(known, minilm.cfg, lambda emb, mask: emb[0], capacity=3, encoder=minilm)
    assert cache.get("pick the red block") == "kept"
    for i in range(10):  # unknown instructions: encoded once, and only the 3 most recent are kept
        assert cache.get(f"press button {i}").shape == (1, 384)
    assert list(cache.recent) == ["press button 7", "press button 8", "press button 9"] and len(known) == 1
    first = cache.get("press button 9")
    assert cache.get("press button 9") is first  # a hit
    with pytest.raises(ValueError, match=r"instruction of \d+ tokens is longer than the minilm text encoder reads "
                                         r"\(32 tokens"):
        cache.get("open the drawer " * 20)
    t = time.perf_counter()
    with pytest.raises(ValueError, match="instruction of 6000000 characters is longer than"):
        cache.get("x" * 6_000_000)  # refused before tokenising
    assert time.perf_counter() - t < 0.5
    with pytest.raises(KeyError, match="unknown instruction"):
        InstructionCache({}, None, lambda e, m: e).get("juggle")
    with pytest.raises(TypeError, match="instruction must be a str"):
        cache.get(7)
