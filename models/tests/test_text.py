"""Text encoders: tokenization rules, shapes, determinism, padding, MiniLM sanity, CLIP
from a local checkpoint (a random small one), ONNX export of the MiniLM tower."""

import json

import numpy as np
import pytest
import torch
from tokenizers import Tokenizer

from pmg.text import (
    DEFAULT_MAX_TOKENS,
    PAD_ID,
    load_text_encoder,
    mean_pooled,
    text_encoder_from_manifest_entry,
)


@pytest.fixture(scope="module")
def tiny():
    return load_text_encoder("tiny-random")


@pytest.fixture(scope="module")
def minilm():
    return load_text_encoder("minilm-l6-v2")


def test_tiny_shapes_and_mask(tiny):
    assert tiny.kind == "tiny-random" and tiny.dim == 32 and tiny.max_tokens == 32
    assert isinstance(tiny.tokenizer, Tokenizer)
    ids, mask = tiny.tokenize(["a person walks forward", "jumps", ""])
    assert ids.dtype == torch.int64 and mask.dtype == torch.int64
    assert ids.shape == mask.shape == (3, 6)  # [CLS] a person walks forward [SEP]
    assert mask.sum(1).tolist() == [6, 3, 2]
    assert (ids[mask == 0] == PAD_ID).all()
    feats, valid = tiny.encode(["a person walks forward", "jumps", ""])
    assert feats.shape == (3, 6, 32) and feats.dtype == torch.float32
    assert valid.dtype == torch.bool and valid.tolist()[1] == [True] * 3 + [False] * 3
    assert (feats[~valid] == 0).all()  # padded positions are exactly 0


def test_tiny_vocabulary_and_unknown_words(tiny):
    ids, _ = tiny.tokenize(["A Person WALKS, then blorfs."])
    toks = [tiny.tokenizer.id_to_token(i) for i in ids[0].tolist()]
    assert toks == ["[CLS]", "a", "person", "walks", ",", "then", "[UNK]", ".", "[SEP]"]


def test_tiny_deterministic_across_instances(tiny):
    other = load_text_encoder("tiny-random")
    f1, _ = tiny.encode(["someone jumps up and down"])
    f2, _ = other.encode(["someone jumps up and down"])
    assert torch.equal(f1, f2)
    f3, _ = load_text_encoder("tiny-random", seed=1).encode(["someone jumps up and down"])
    assert not torch.allclose(f1, f3)


def test_padding_does_not_change_valid_features(tiny):
    batch, valid = tiny.encode(["a person walks forward slowly and then turns", "jumps"])
    solo, _ = tiny.encode(["jumps"])
    n = int(valid[1].sum())
    assert torch.allclose(batch[1, :n], solo[0], atol=1e-6)


def test_too_long_text_is_an_error_naming_it(tiny):
    long = " ".join(["walk"] * 40)
    with pytest.raises(ValueError, match="walk walk") as e:
        tiny.tokenize(["fine", long])
    assert "42 tokens" in str(e.value) and "max_tokens=32" in str(e.value)
    ok = " ".join(["walk"] * 30)  # 30 + [CLS] + [SEP] = 32: allowed, never truncated
    ids, mask = tiny.tokenize([ok])
    assert ids.shape == (1, 32) and int(mask.sum()) == 32


def test_tokenizer_json_has_no_truncation_or_padding(tiny):
    doc = json.loads(tiny.tokenizer_json())
    assert doc["truncation"] is None and doc["padding"] is None
    tok = Tokenizer.from_str(tiny.tokenizer_json())
    assert tok.encode("a person walks").ids == tiny.tokenizer.encode("a person walks").ids


def test_from_manifest_entry(tiny):
    again = text_encoder_from_manifest_entry(tiny.manifest_entry())
    f1, _ = tiny.encode(["a man waves"])
    f2, _ = again.encode(["a man waves"])
    assert torch.equal(f1, f2)


def test_unknown_kind():
    with pytest.raises(ValueError, match="unknown text encoder kind"):
        load_text_encoder("glove")
    with pytest.raises(ValueError, match="checkpoint"):
        load_text_encoder("clip-vit-b32")


def test_minilm(minilm):
    assert minilm.kind == "minilm-l6-v2" and minilm.dim == 384
    assert minilm.max_tokens == DEFAULT_MAX_TOKENS["minilm-l6-v2"] == 64
    assert not minilm.training and not any(p.requires_grad for p in minilm.parameters())
    texts = ["a person walks forward", "someone is walking straight ahead", "a man jumps up and down", ""]
    feats, valid = minilm.encode(texts)
    assert feats.shape[0] == 4 and feats.shape[2] == 384
    assert valid.sum(1).tolist()[3] == 2  # "" -> [CLS] [SEP]
    e = torch.nn.functional.normalize(mean_pooled(feats, valid), dim=-1)
    sim = e @ e.T
    assert sim[0, 1] > 0.6 and sim[0, 2] < 0.5 and sim[0, 1] > sim[0, 2] + 0.3
    again, _ = minilm.encode(texts[:1])
    assert torch.allclose(again[0], feats[0, : again.shape[1]], atol=1e-5)
    with pytest.raises(ValueError, match="max_tokens=64"):
        minilm.tokenize(["walk " * 70])
    doc = json.loads(minilm.tokenizer_json())
    assert doc["truncation"] is None and doc["padding"] is None


def test_minilm_onnx_matches_torch(minilm, tmp_path):
    import onnxruntime as ort

    from pmg.export import TextEncoderGraph, export_graph

    path = tmp_path / "text_encoder.onnx"
    export_graph("text_encoder", TextEncoderGraph(minilm), minilm.tokenize(["a person walks", "a man", ""]),
                 path, max_tokens=minilm.max_tokens)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for texts in (["a person walks forward then turns left", "jumps", "", "someone runs"], ["wave"]):
        ids, mask = minilm.tokenize(texts)
        got = sess.run(None, {"input_ids": ids.numpy(), "attention_mask": mask.numpy()})[0]
        with torch.no_grad():
            ref = minilm(ids, mask).numpy()
        assert np.abs(got - ref).max() < 1e-4


def _tiny_clip_dir(d):
    from tokenizers import models, normalizers, pre_tokenizers, processors, trainers
    from transformers import CLIPTextConfig, CLIPTextModel

    tok = Tokenizer(models.BPE(unk_token="<|endoftext|>"))
    tok.normalizer = normalizers.Lowercase()
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    trainer = trainers.BpeTrainer(vocab_size=120, special_tokens=["<|startoftext|>", "<|endoftext|>"],
                                  show_progress=False)
    tok.train_from_iterator(["a person walks forward", "a man jumps up and down", "someone runs in a circle"] * 3,
                            trainer)
    tok.post_processor = processors.TemplateProcessing(
        single="<|startoftext|> $A <|endoftext|>", special_tokens=[("<|startoftext|>", 0), ("<|endoftext|>", 1)])
    tok.save(str(d / "tokenizer.json"))
    cfg = CLIPTextConfig(vocab_size=tok.get_vocab_size(), hidden_size=48, intermediate_size=96, num_hidden_layers=2,
                         num_attention_heads=2, max_position_embeddings=77, bos_token_id=0, eos_token_id=1,
                         pad_token_id=1)
    torch.manual_seed(0)
    CLIPTextModel(cfg).save_pretrained(str(d))
    return d


def test_clip_from_local_checkpoint(tmp_path):
    d = _tiny_clip_dir(tmp_path)
    enc = load_text_encoder("clip-vit-b32", checkpoint=str(d))
    assert enc.kind == "clip-vit-b32" and enc.dim == 48 and enc.max_tokens == 77
    feats, valid = enc.encode(["a person walks forward", "a man jumps", ""])
    assert feats.shape[0] == 3 and feats.shape[2] == 48
    assert valid.sum(1).tolist()[2] == 2
    assert (feats[~valid] == 0).all()
    solo, _ = enc.encode(["a man jumps"])
    assert torch.allclose(solo[0], feats[1, : solo.shape[1]], atol=1e-5)
    # the features are the last layer after the final LayerNorm
    ids, mask = enc.tokenize(["a person walks forward"])
    with torch.no_grad():
        ref = enc.clip(input_ids=ids, attention_mask=mask).last_hidden_state
    assert torch.allclose(enc(ids, mask), ref)
    with pytest.raises(ValueError, match="max_tokens=77"):
        enc.tokenize(["a " * 80])
    with pytest.raises(FileNotFoundError):
        load_text_encoder("clip-vit-b32", checkpoint=str(tmp_path / "nope"))

    # its ONNX export (the text_encoder graph of a CLIP bundle) matches PyTorch
    import onnxruntime as ort

    from pmg.export import TextEncoderGraph, export_graph

    path = export_graph("text_encoder", TextEncoderGraph(enc), enc.tokenize(["a person walks", "a man", ""]),
                        tmp_path / "clip.onnx", max_tokens=enc.max_tokens)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    ids, mask = enc.tokenize(["someone runs in a circle", "a", "a person walks forward", ""])
    got = sess.run(None, {"input_ids": ids.numpy(), "attention_mask": mask.numpy()})[0]
    with torch.no_grad():
        assert np.abs(got - enc(ids, mask).numpy()).max() < 1e-4
