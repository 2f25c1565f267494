"""Tests for sphere_jax.models.dinov2_weights: DINOv2 renaming from .pth and HF safetensors.

Oracles are files written by real torch / the official code (tests/fixtures/make_dinov2_fixture.py):
the reduced DINOv2 saved both as a torch state dict and as Hugging Face safetensors. The torch
file reader itself is tested in tests/test_torch_pth.py.
"""

import pathlib

import numpy as np
import pytest
import safetensors.numpy

from sphere_jax.models import dinov2_weights as ci

FIXTURES = pathlib.Path(__file__).parent / "fixtures" / "dinov2"
PTH = FIXTURES / "vit_tiny.pth"
HF = FIXTURES / "vit_tiny.safetensors"


def test_pth_and_safetensors_hold_the_same_weights():
  raw = ci.read_torch_state_dict(PTH)
  hf = safetensors.numpy.load_file(HF)
  renamed = ci.official_from_hf(hf, str(HF))
  assert sorted(renamed) == sorted(raw)
  for key in raw:
    np.testing.assert_array_equal(renamed[key], raw[key], err_msg=key)


def test_both_formats_give_identical_params_in_our_layout():
  from_pth = ci.load_dinov2_weights(PTH)
  from_hf = ci.load_dinov2_weights(HF)
  assert sorted(map(str, from_pth)) == sorted(map(str, from_hf))
  for path, value in from_pth.items():
    np.testing.assert_array_equal(value, from_hf[path], err_msg=str(path))
  raw = ci.read_torch_state_dict(PTH)
  # The layout changes, checked against the raw torch arrays.
  np.testing.assert_array_equal(
    from_pth[("blocks", 1, "attn", "qkv", "kernel")], raw["blocks.1.attn.qkv.weight"].T
  )
  np.testing.assert_array_equal(
    from_pth[("patch_embed", "kernel")][3, 5, 2], raw["patch_embed.proj.weight"][:, 2, 3, 5]
  )
  np.testing.assert_array_equal(from_pth[("norm", "scale")], raw["norm.weight"])
  np.testing.assert_array_equal(from_pth[("blocks", 0, "ls2", "gamma")], raw["blocks.0.ls2.gamma"])
  assert len(from_pth) == 7 + 2 * 14


def test_chunked_block_names_are_accepted():
  raw = ci.read_torch_state_dict(PTH)
  # block_chunks=1 writes blocks.<chunk>.<i>.*; same weights.
  chunked = {k.replace("blocks.", "blocks.0.", 1): v for k, v in raw.items()}
  a = ci.params_from_official(raw, "plain")
  b = ci.params_from_official(chunked, "chunked")
  assert a.keys() == b.keys()


@pytest.mark.parametrize(
  "edit, message",
  [
    (lambda d: d.pop("blocks.1.mlp.fc2.bias"), "missing key 'blocks.1.mlp.fc2.bias'"),
    (lambda d: d.pop("pos_embed"), "missing key 'pos_embed'"),
    (lambda d: d.update({"head.weight": np.zeros(3)}), "unexpected key 'head.weight'"),
    (lambda d: d.update({"register_tokens": np.zeros(3)}), "unexpected key 'register_tokens'"),
  ],
)
def test_official_key_errors_name_the_key_and_file(edit, message):
  raw = dict(ci.read_torch_state_dict(PTH))
  edit(raw)
  with pytest.raises(ci.CheckpointError, match=f"some.pth: {message}"):
    ci.params_from_official(raw, "some.pth")


@pytest.mark.parametrize(
  "edit, message",
  [
    (
      lambda d: d.pop("encoder.layer.1.layer_scale2.lambda1"),
      "missing key 'encoder.layer.1.layer_scale2.lambda1'",
    ),
    (
      lambda d: d.pop("encoder.layer.0.attention.output.dense.weight"),
      "missing key 'encoder.layer.0.attention.output.dense.weight'",
    ),
    (
      lambda d: d.pop("encoder.layer.0.attention.attention.value.bias"),
      "missing key 'encoder.layer.0.attention.attention.value.bias'",
    ),
    (lambda d: d.pop("embeddings.mask_token"), "missing key 'embeddings.mask_token'"),
    (
      lambda d: d.update({"encoder.layer.0.mlp.fc3.weight": np.zeros(2, np.float32)}),
      "unexpected key 'encoder.layer.0.mlp.fc3.weight'",
    ),
    (
      lambda d: d.update({"encoder.layer.1.attention.attention.key.bias": np.zeros(5, np.float32)}),
      "query/key/value shapes differ",
    ),
  ],
)
def test_safetensors_key_errors_name_the_hf_key_and_file(tmp_path, edit, message):
  tensors = safetensors.numpy.load_file(HF)
  edit(tensors)
  path = tmp_path / "model.safetensors"
  safetensors.numpy.save_file(tensors, path)
  with pytest.raises(ci.CheckpointError, match=message) as err:
    ci.load_dinov2_weights(path)
  assert str(path) in str(err.value)


def test_transformers_v5_attention_names_are_accepted(tmp_path):
  tensors = safetensors.numpy.load_file(HF)
  renames = {
    "attention.attention.query": "attention.q_proj",
    "attention.attention.key": "attention.k_proj",
    "attention.attention.value": "attention.v_proj",
    "attention.output.dense": "attention.o_proj",
  }
  v5 = {}
  for key, value in tensors.items():
    for old, new in renames.items():
      key = key.replace(old, new)
    v5[key] = value
  assert v5.keys() != tensors.keys()
  safetensors.numpy.save_file(v5, tmp_path / "v5.safetensors")
  got = ci.load_dinov2_weights(tmp_path / "v5.safetensors")
  want = ci.load_dinov2_weights(HF)
  for path, value in want.items():
    np.testing.assert_array_equal(got[path], value)


def test_legacy_and_garbage_files_are_refused(tmp_path):
  with pytest.raises(ci.CheckpointError, match="legacy.pth: legacy .pre-zip. torch serialization"):
    ci.load_dinov2_weights(FIXTURES / "legacy.pth")
  junk = tmp_path / "junk.bin"
  junk.write_bytes(b"\x00\x01not a checkpoint at all")
  with pytest.raises(ci.CheckpointError, match="junk.bin: not a torch.save zip archive"):
    ci.load_dinov2_weights(junk)
  with pytest.raises(FileNotFoundError, match="nowhere.pth"):
    ci.load_dinov2_weights(tmp_path / "nowhere.pth")


def test_official_key_names_our_paths():
  assert ci.official_key(("blocks", 4, "attn", "qkv", "kernel")) == "blocks.4.attn.qkv.weight"
  assert ci.official_key(("patch_embed", "kernel")) == "patch_embed.proj.weight"
  assert ci.official_key(("norm", "scale")) == "norm.weight"
