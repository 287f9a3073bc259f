"""Checkpoint round trip in the released StreamVLN layout, and clear errors for broken folders."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file
from transformers import GenerationConfig, SiglipVisionModel

from models.checkpoints import seeded
from models.compat import siglip_body
from models.streamvln import PROJECT_FIELDS, TOWER_FOLDER, StreamVLN


def released(folder: Path, **changes) -> dict:
    """Rewrite `folder/config.json` as a release writes it (none of this project's fields), plus `changes`."""
    cfg = {k: v for k, v in json.loads((folder / "config.json").read_text()).items() if k not in PROJECT_FIELDS}
    cfg.update(changes)
    (folder / "config.json").write_text(json.dumps(cfg))
    return cfg


def copy_checkpoint(folder: Path, to: Path) -> Path:
    shutil.copytree(folder, to, dirs_exist_ok=True)
    return to


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    folder = tmp_path_factory.mktemp("streamvln_tiny")
    model = StreamVLN.from_preset("tiny", seed=5)
    model.save_pretrained(folder, max_shard_bytes=200_000)
    return folder, model


def test_layout_uses_release_names(ckpt):
    folder, _ = ckpt
    index = json.loads((folder / "model.safetensors.index.json").read_text())
    keys = set(index["weight_map"])
    assert len(set(index["weight_map"].values())) > 1  # sharded
    assert "model.vision_tower.vision_tower.vision_model.embeddings.patch_embedding.weight" in keys
    assert {
        "model.mm_projector.0.weight",
        "model.mm_projector.2.bias",
        "model.embed_tokens.weight",
        "model.norm.weight",
        "lm_head.weight",
        "model.layers.0.self_attn.q_proj.weight",
    } <= keys
    assert not any(k.startswith("model.vision_tower.vision_tower.vision_model.head") for k in keys)
    cfg = json.loads((folder / "config.json").read_text())
    assert cfg["model_type"] == "llava_qwen" and cfg["mm_projector_type"] == "mlp2x_gelu"
    assert (folder / "tokenizer.json").is_file()


def test_round_trip_same_weights_and_actions(ckpt):
    folder, model = ckpt
    loaded = StreamVLN.from_pretrained(str(folder), dtype="float32", window=8, max_new_tokens=4)
    for (k, a), (_, b) in zip(sorted(model.state_dict().items()), sorted(loaded.state_dict().items())):
        assert torch.equal(a, b), k
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(3)]
    model.window_size, model.max_new_tokens = 8, 4
    for m in (model, loaded):
        m.reset("go to the door.")
    assert [model.act(f) for f in frames] == [loaded.act(f) for f in frames]
    assert torch.equal(model.last_logits, loaded.last_logits)


def test_keep_positions_is_saved_and_absent_from_a_release_means_false(ckpt, tmp_path):
    assert StreamVLN.from_pretrained(str(ckpt[0]), dtype="float32").keep_positions is False
    cfg = json.loads((ckpt[0] / "config.json").read_text())
    assert cfg["keep_positions"] is False
    model = StreamVLN.from_preset("zoo_miniworld", seed=0)
    assert model.keep_positions is True
    model.save_pretrained(tmp_path, tower="stprune/siglip-zoo_miniworld")
    assert StreamVLN.from_pretrained(str(tmp_path), dtype="float32").keep_positions is True
    released(tmp_path)
    loaded = StreamVLN.from_pretrained(str(tmp_path), dtype="float32")
    assert (loaded.keep_positions, loaded.window_size, loaded.num_history) == (False, 32, 8)


def test_one_project_field_missing_is_named(ckpt, tmp_path):
    folder = copy_checkpoint(ckpt[0], tmp_path / "ck")
    cfg = json.loads((folder / "config.json").read_text())
    del cfg["keep_positions"]
    (folder / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match=r"config.json: has this project's field.* but not keep_positions"):
        StreamVLN.from_pretrained(str(folder))


@pytest.mark.parametrize(
    "field", ["rope_theta", "num_key_value_heads", "hidden_act", "mm_vision_tower", "mm_spatial_pool_mode"]
)
def test_a_missing_required_field_is_named(ckpt, tmp_path, field):
    folder = copy_checkpoint(ckpt[0], tmp_path / "ck")
    cfg = json.loads((folder / "config.json").read_text())
    del cfg[field]
    (folder / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match=rf"{folder / 'config.json'}: missing field\(s\) {field} "):
        StreamVLN.from_pretrained(str(folder))


def test_sliding_window_is_refused(ckpt, tmp_path):
    folder = copy_checkpoint(ckpt[0], tmp_path / "ck")
    released(folder, use_sliding_window=True)
    with pytest.raises(ValueError, match="use_sliding_window true is not supported"):
        StreamVLN.from_pretrained(str(folder))


def test_bf16_load(ckpt):
    loaded = StreamVLN.from_pretrained(str(ckpt[0]), dtype="bfloat16", max_new_tokens=2)
    assert loaded.llm.lm_head.weight.dtype == torch.bfloat16
    loaded.reset("go.")
    assert loaded.act(np.zeros((32, 32, 3), dtype=np.uint8)) in range(4)


def test_missing_key_is_named(ckpt, tmp_path):
    copy_checkpoint(ckpt[0], tmp_path)
    index = json.loads((tmp_path / "model.safetensors.index.json").read_text())
    shard = index["weight_map"]["model.mm_projector.2.bias"]
    tensors = load_file(tmp_path / shard)
    del tensors["model.mm_projector.2.bias"]
    save_file(tensors, tmp_path / shard)
    with pytest.raises(KeyError, match=r"missing keys \['mm_projector.2.bias'\]"):
        StreamVLN.from_pretrained(str(tmp_path))


def test_corrupted_files_are_named(ckpt, tmp_path):
    copy_checkpoint(ckpt[0], tmp_path)
    shard = sorted(tmp_path.glob("*.safetensors"))[1]
    shard.write_bytes(shard.read_bytes()[:1000])  # an interrupted download
    with pytest.raises(ValueError, match=f"{shard.name}: not a readable safetensors file"):
        StreamVLN.from_pretrained(str(tmp_path))
    index = json.loads((tmp_path / "model.safetensors.index.json").read_text())
    index["weight_map"]["lm_head.weight"] = "../elsewhere.safetensors"
    (tmp_path / "model.safetensors.index.json").write_text(json.dumps(index))
    with pytest.raises(
        ValueError, match="shard names must be file names inside the checkpoint folder, got '../elsewhere"
    ):
        StreamVLN.from_pretrained(str(tmp_path))
    (tmp_path / "model.safetensors.index.json").write_text('{"weight_map": ')
    with pytest.raises(
        ValueError, match="model.safetensors.index.json: not a safetensors index .invalid JSON at line 1"
    ):
        StreamVLN.from_pretrained(str(tmp_path))
    (tmp_path / "config.json").write_text('{"model_type": "llava_qwen",\n "hidden_size": 8,,}')
    with pytest.raises(ValueError, match="config.json: not a checkpoint config .invalid JSON at line 2, column 19"):
        StreamVLN.from_pretrained(str(tmp_path))
    (tmp_path / "config.json").write_text("[]")
    with pytest.raises(ValueError, match="config.json: not a checkpoint config .a JSON object., got a JSON list"):
        StreamVLN.from_pretrained(str(tmp_path))


def test_missing_files_say_what_was_expected(tmp_path):
    with pytest.raises(FileNotFoundError, match="config.json"):
        StreamVLN.from_pretrained(str(tmp_path))


def test_vision_window_is_saved_and_absent_from_a_release_means_global_attention(ckpt, tmp_path):
    assert StreamVLN.from_pretrained(str(ckpt[0]), dtype="float32").vision.window is None
    model = StreamVLN.from_preset("zoo_miniworld", seed=0, vision={"num_hidden_layers": 1}, vision_window=1)
    model.save_pretrained(tmp_path, tower="stprune/siglip-zoo_miniworld")
    loaded = StreamVLN.from_pretrained(str(tmp_path), dtype="float32")
    assert loaded.vision.window == 1 and len(siglip_body(loaded.vision.vision_tower).encoder.layers) == 1
    pixels = torch.rand(2, 3, 112, 112) * 2 - 1
    with torch.no_grad():
        assert torch.equal(model.vision.encode(pixels)[0], loaded.vision.encode(pixels)[0])
    released(tmp_path)
    assert StreamVLN.from_pretrained(str(tmp_path), dtype="float32").vision.window is None


def test_stop_bias_is_saved_absent_from_a_release_means_zero_and_the_caller_overrides_it(tmp_path):
    model = StreamVLN.from_preset("tiny", seed=0, stop_bias=-0.5)
    model.save_pretrained(tmp_path, tower="stprune/siglip-tiny")
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["stop_bias"] == -0.5
    assert StreamVLN.from_pretrained(str(tmp_path), dtype="float32").stop_bias == -0.5
    assert StreamVLN.from_pretrained(str(tmp_path), dtype="float32", stop_bias=1.0).stop_bias == 1.0
    released(tmp_path)
    assert StreamVLN.from_pretrained(str(tmp_path), dtype="float32").stop_bias == 0.0


def test_seeded_draws_with_one_thread_and_restores_the_callers_count():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with seeded(3):
            assert torch.get_num_threads() == 1
            drawn = torch.empty(5000).uniform_()
        assert torch.get_num_threads() == 2
        torch.manual_seed(3)
        assert torch.equal(drawn, torch.empty(5000).uniform_())
        with pytest.raises(RuntimeError, match="inside"), seeded(0):
            raise RuntimeError("inside")
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_preset_weights_do_not_depend_on_the_callers_threads():
    before = torch.get_num_threads()
    try:
        weights = []
        for threads in (1, 2):
            torch.set_num_threads(threads)
            model = StreamVLN.from_preset("zoo_miniworld", seed=0, vision={"num_hidden_layers": 1, "image_size": 168})
            weights.append(model.state_dict())
            assert torch.get_num_threads() == threads
    finally:
        torch.set_num_threads(before)
    assert weights[0].keys() == weights[1].keys()
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])


def test_a_preset_lm_shape_from_llm_is_saved_and_loaded(tmp_path):
    model = StreamVLN.from_preset("zoo_miniworld", seed=0, llm={"hidden_size": 192, "num_hidden_layers": 4})
    cfg = model.llm.config
    assert (cfg.hidden_size, cfg.num_hidden_layers, cfg.intermediate_size, cfg.num_attention_heads) == (192, 4, 256, 4)
    assert model.mm_projector[2].out_features == 192
    model.save_pretrained(tmp_path, tower="stprune/siglip-zoo_miniworld")
    loaded = StreamVLN.from_pretrained(str(tmp_path), dtype="float32")
    assert (loaded.llm.config.hidden_size, len(loaded.llm.model.layers)) == (192, 4)
    state, back = model.state_dict(), loaded.state_dict()
    assert state.keys() == back.keys() and all(torch.equal(state[k], back[k]) for k in state)


def test_the_tower_folder_is_written_for_the_authors_loader(ckpt):
    folder, model = ckpt
    cfg = json.loads((folder / "config.json").read_text())
    tower = Path(cfg["mm_vision_tower"])
    assert tower == (folder / TOWER_FOLDER).resolve() and "siglip" in str(tower)  # their builder needs "siglip"
    settings = json.loads((tower / "config.json").read_text())
    vision = model.vision.config
    assert settings["model_type"] == "siglip_vision_model"
    assert settings["num_hidden_layers"] == vision.num_hidden_layers + 1  # their loader drops the last layer
    assert (settings["num_attention_heads"], settings["image_size"]) == (vision.num_attention_heads, 384)
    stock = SiglipVisionModel.from_pretrained(str(tower)).eval()  # what their `SigLipVisionModel.from_pretrained` reads
    del siglip_body(stock).encoder.layers[-1:]
    pixels = torch.rand(1, 3, 384, 384) * 2 - 1
    with torch.no_grad():
        theirs = stock(pixels, output_hidden_states=True).hidden_states[-1]
        assert torch.equal(theirs, model.vision.encode(pixels)[0])


def test_eos_ids_and_generation_config_are_written_and_read(ckpt, tmp_path):
    folder, model = ckpt
    cfg = json.loads((folder / "config.json").read_text())
    assert cfg["eos_token_id"] == model.end_id
    assert GenerationConfig.from_pretrained(str(folder)).eos_token_id == [model.end_id]
    copy_checkpoint(folder, tmp_path)
    (tmp_path / "generation_config.json").write_text(json.dumps({"eos_token_id": [model.end_id, 7]}))
    assert StreamVLN.from_pretrained(str(tmp_path)).stop_ids == {model.end_id, 7}
    (tmp_path / "generation_config.json").unlink()
    released(tmp_path, eos_token_id=9)
    assert StreamVLN.from_pretrained(str(tmp_path)).stop_ids == {model.end_id, 9}
    (tmp_path / "generation_config.json").write_text(json.dumps({"eos_token_id": "end"}))
    with pytest.raises(ValueError, match="generation_config.json: eos_token_id must be a token id or a list"):
        StreamVLN.from_pretrained(str(tmp_path))


def test_tower_settings_are_read_from_the_tower_config_never_guessed(ckpt, tmp_path):
    folder = copy_checkpoint(ckpt[0], tmp_path / "moved")  # mm_vision_tower still names the original path
    tower = folder / TOWER_FOLDER
    settings = json.loads((tower / "config.json").read_text())
    assert StreamVLN.from_pretrained(str(folder)).vision.config.num_attention_heads == 2  # found inside the copy
    cfg = released(folder, mm_vision_tower="google/siglip-so400m-patch14-384")
    del cfg["vision_config"]
    (folder / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="the known config of google/siglip-so400m-patch14-384: hidden_size is 1152"):
        StreamVLN.from_pretrained(str(folder))  # the hub id's tower is not these weights'
    loaded = StreamVLN.from_pretrained(str(folder), vision_tower=str(tower))  # as the authors' --vision_tower_path
    assert loaded.vision.config.num_attention_heads == 2 and loaded.vision.config.image_size == 384
    (folder / "config.json").write_text(json.dumps({**cfg, "mm_vision_tower": "elsewhere/siglip-local"}))
    with pytest.raises(ValueError, match="mm_vision_tower 'elsewhere/siglip-local' is neither a SigLIP folder"):
        StreamVLN.from_pretrained(str(folder))  # no folder, no known id, no vision_config: refuse
    (folder / "config.json").write_text(json.dumps({**cfg, "mm_vision_tower": TOWER_FOLDER}))
    (tower / "config.json").write_text(
        json.dumps({"model_type": "siglip", "vision_config": {**settings, "num_attention_heads": 4}})
    )
    assert StreamVLN.from_pretrained(str(folder)).vision.config.num_attention_heads == 4  # a full SigLIP config
    for change, message in [
        ({"num_attention_heads": None}, "no num_attention_heads"),
        ({"image_size": 224}, "image_size 224 with patch 14 does not give the weights' 27x27 grid"),
        ({"num_attention_heads": 3}, "num_attention_heads 3 must divide hidden_size 32"),
        ({"intermediate_size": 65}, "intermediate_size is 65, but the checkpoint's weights have 64"),
    ]:
        bad = {k: v for k, v in {**settings, **change}.items() if v is not None}
        (tower / "config.json").write_text(json.dumps(bad))
        with pytest.raises(ValueError, match=f"{tower / 'config.json'}: {message}"):
            StreamVLN.from_pretrained(str(folder))
