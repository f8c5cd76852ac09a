"""TrainConfig: presets, JSON round trip, clear errors, CLI options; the learning-rate schedules."""

import json
import math
from dataclasses import fields, replace

import pytest
from click.testing import CliRunner

from nemopose.cli import main
from nemopose.engine.config import (
    PRESETS,
    ConfigError,
    TrainConfig,
    apply_overrides,
    config_from_json,
    load_config,
    save_config,
)
from nemopose.engine.schedule import learning_rate


def test_paper_preset_holds_the_published_setup():
    p = PRESETS["paper"]
    assert (p.backbone, p.pretrained, p.lr, p.weight_decay, p.batch_size, p.epochs) == (
        "resnet50",
        "imagenet",
        1e-4,
        1e-4,
        108,
        800,
    )
    assert (p.temperature, p.num_background, p.remove_near_pix, p.clutter_weight, p.clutter_reg_weight) == (
        0.07,
        5,
        48.0,
        0.005,
        0.1,
    )
    assert (p.num_clutter, p.bank_momentum, p.feature_dim) == (2560, 0.9, 128)
    # the release's rules: bank means over the whole batch, background cells off every vertex
    g = PRESETS["gpu-quick"]
    assert (p.vertex_mean, p.background_cells) == (g.vertex_mean, g.background_cells) == ("batch", "no_vertex")
    assert p.loss_config().background_cells == "no_vertex"
    q = PRESETS["cpu-quick"]
    assert (q.backbone, q.pretrained, q.device) == ("resnet18", "none", "cpu") and q.batch_size < p.batch_size


def test_json_round_trip_and_loss_config(tmp_path):
    cfg = replace(
        PRESETS["cpu-quick"], data="/x", category="car", lr_milestones=(3, 7), decoder_channels=(64, 32), amp=True
    )
    path = save_config(cfg, tmp_path)
    assert path.name == "config.json"
    back = load_config(tmp_path)
    assert back == cfg and back.lr_milestones == (3, 7)
    loss = back.loss_config()
    assert (loss.temperature, loss.stride, loss.remove_near_pix) == (cfg.temperature, 8, cfg.remove_near_pix)


def test_unknown_key_wrong_type_and_range_name_the_file_and_key(tmp_path):
    path = tmp_path / "config.json"
    good = TrainConfig().to_json()
    path.write_text(json.dumps({**good, "lerning_rate": 0.1}))
    with pytest.raises(ConfigError, match=r"config\.json.*unknown key 'lerning_rate'"):
        load_config(path)
    path.write_text(json.dumps({**good, "batch_size": "many"}))
    with pytest.raises(ConfigError, match=r"config\.json.*batch_size.*integer"):
        load_config(path)
    path.write_text(json.dumps({**good, "backbone": "vgg"}))
    with pytest.raises(ConfigError, match=r"backbone.*resnet50"):
        load_config(path)
    path.write_text(json.dumps({**good, "lr": -1}))
    with pytest.raises(ConfigError, match=r"lr"):
        load_config(path)
    path.write_text("{not json")
    with pytest.raises(ConfigError, match=r"config\.json.*not valid JSON"):
        load_config(path)
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.json")
    # ints are accepted for float fields and become floats; missing keys take defaults
    cfg = config_from_json({"lr": 1, "epochs": 3})
    assert cfg.lr == 1.0 and isinstance(cfg.lr, float) and cfg.epochs == 3 and cfg.batch_size == 108


def test_bad_values_raise_config_error():
    from nemopose.baseline.config import BaselineConfig

    for cls in (TrainConfig, BaselineConfig):  # --lr inf trained to a "non-finite loss" that did not name --lr
        with pytest.raises(ConfigError, match=r"Config.lr (\(--lr\) )?must be a finite number; got inf"):
            cls(lr=float("inf"))
    with pytest.raises(ConfigError, match="accumulation_steps"):
        TrainConfig(batch_size=2, accumulation_steps=4)
    with pytest.raises(ConfigError, match="lr_milestones"):
        TrainConfig(lr_milestones=(5, 3))
    with pytest.raises(ConfigError, match="amp"):
        TrainConfig(amp="yes")
    with pytest.raises(ConfigError, match="decoder_channels"):
        TrainConfig(decoder_channels=(8,))
    with pytest.raises(ConfigError, match="occluder_patches"):
        TrainConfig(occluder_patches=-0.1)
    with pytest.raises(ConfigError, match="--data"):
        TrainConfig(category="car").check_ready()
    with pytest.raises(ConfigError, match="nonsense"):
        apply_overrides(TrainConfig(), {"nonsense": 1})


def test_every_field_has_a_cli_option_with_help():
    result = CliRunner().invoke(main, ["train", "--help"], terminal_width=200)
    assert result.exit_code == 0, result.output
    for f in fields(TrainConfig):
        assert f.metadata["help"].strip()
        flag = "--" + f.metadata.get("flag", f.name).replace("_", "-")
        assert flag in result.output, flag
    for flag in ("--out", "--preset", "--resume", "--config", "--amp / --no-amp"):
        assert flag in result.output


def test_every_baseline_field_has_a_flag_that_errors_name():
    from nemopose.baseline.config import BaselineConfig

    result = CliRunner().invoke(main, ["baseline", "train", "--help"], terminal_width=200)
    assert result.exit_code == 0, result.output
    for f in fields(BaselineConfig):
        assert "--" + f.metadata.get("flag", f.name).replace("_", "-") in result.output, f.name
    with pytest.raises(
        ConfigError, match=r"^BaselineConfig.lr_min \(--lr-min\) must be in \[0, lr = 0.0001\]; got 1.0$"
    ):
        BaselineConfig(lr_min=1.0)
    with pytest.raises(
        ConfigError, match=r"^BaselineConfig.categories \(--category\) must be a list of names; got \(''"
    ):
        BaselineConfig(categories=("",))


@pytest.mark.parametrize(
    "values, message",
    [
        (dict(epochs=0), "BaselineConfig.epochs (--epochs) must be >= 1; got 0"),
        (dict(input_scale=0.0), "BaselineConfig.input_scale (--input-scale) must be > 0; got 0.0"),
        (dict(occluder_patches=2), "BaselineConfig.occluder_patches (--occluder-patches) must be in [0, 1]; got 2.0"),
        (dict(lr_min=-1.0), "BaselineConfig.lr_min (--lr-min) must be in [0, lr = 0.0001]; got -1.0"),
        (dict(num_workers=-1), "BaselineConfig.num_workers (--num-workers) must be >= 0; got -1"),
    ],
)
def test_baseline_bounds_declared_with_the_fields_are_checked_by_the_config_and_the_cli(values, message):
    from nemopose.baseline.config import BaselineConfig

    with pytest.raises(ConfigError) as err:
        BaselineConfig(**values)
    assert str(err.value) == message
    # the same bounds refuse the flag before anything runs (click's usage error)
    ((name, value),) = values.items()
    flag = "--" + name.replace("_", "-")
    args = ["baseline", "train", "--data", ".", "--mode", "specific", "--out", "x", flag, str(value)]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 2 and f"Invalid value for '--{name.replace('_', '-')}'" in result.output, result.output


def test_baseline_help_shows_each_fields_help_and_default():
    result = CliRunner().invoke(main, ["baseline", "train", "--help"], terminal_width=300)
    assert "Epochs (passes over the training split). [default: 60]  [x>=1]" in result.output
    assert "--backbone [resnet50|resnet18]" in result.output and "--lr-milestones N[,N...]" in result.output
    lr_inf = ["baseline", "train", "--data", ".", "--mode", "general", "--out", "x", "--lr", "inf"]
    result = CliRunner().invoke(main, lr_inf)
    assert result.exit_code == 2 and "inf is not a finite number" in result.output


@pytest.mark.parametrize(
    "values, message",
    [
        (dict(batch_size=0), "TrainConfig.batch_size (--batch-size) must be >= 1; got 0"),
        (dict(occluder_patches=2.0), "TrainConfig.occluder_patches (--occluder-patches) must be in [0, 1]; got 2.0"),
        (
            dict(mesh_type="x"),
            "TrainConfig.mesh_type (--mesh) must be one of ['multi_cuboid', 'single_cuboid', 'cad']; got 'x'",
        ),
        (dict(lr=0.01, lr_min=0.1), "TrainConfig.lr_min (--lr-min) must be in [0, lr = 0.01]; got 0.1"),
        (dict(num_workers=-1), "TrainConfig.num_workers (--num-workers) must be >= 0; got -1"),
    ],
)
def test_errors_name_the_key_the_flag_and_the_allowed_range(values, message):
    with pytest.raises(ConfigError) as err:
        TrainConfig(**values)
    assert str(err.value) == message


def test_cli_errors_are_clean(tmp_path):
    result = CliRunner().invoke(
        main, ["train", "--out", str(tmp_path / "run"), "--preset", "cpu-quick", "--category", "x"]
    )
    assert result.exit_code != 0 and "--data" in result.output and "Traceback" not in result.output
    result = CliRunner().invoke(
        main,
        ["train", "--out", str(tmp_path / "run"), "--data", str(tmp_path), "--category", "x", "--lr-milestones", "1,a"],
    )
    assert result.exit_code != 0 and "comma-separated integers" in result.output


def test_path_fields_are_stored_absolute_so_a_run_resumes_from_any_directory(tmp_path, monkeypatch):
    from nemopose.baseline.config import BaselineConfig
    from nemopose.baseline.config import config_from_json as baseline_from_json

    monkeypatch.chdir(tmp_path)
    cfg = TrainConfig(data="data/synth", category="car", init_from="runs/multi")
    assert (cfg.data, cfg.init_from) == (str(tmp_path / "data" / "synth"), str(tmp_path / "runs" / "multi"))
    assert TrainConfig().data == "" and TrainConfig().init_from == ""  # unset stays unset
    assert json.loads(save_config(cfg, tmp_path).read_text())["data"] == str(tmp_path / "data" / "synth")
    # a config.json written with relative paths (an earlier version) reads them against the working directory
    assert config_from_json({"data": "../d", "category": "car"}).data == str(tmp_path.parent / "d")
    assert BaselineConfig(data="d", categories=("car",)).data == str(tmp_path / "d")
    assert baseline_from_json({"data": "d"}).data == str(tmp_path / "d")


def test_resume_of_a_folder_without_a_run_says_so(tmp_path):
    result = CliRunner().invoke(main, ["train", "--out", str(tmp_path / "ghost"), "--resume"])
    assert result.exit_code != 0 and "Traceback" not in result.output
    assert f"{tmp_path / 'ghost'} holds no run to resume (no config.json); check --out" in result.output
    # --preset with --resume: refused, naming the field, when it does not give the saved run
    save_config(replace(PRESETS["paper"], data=str(tmp_path / "d"), category="car"), tmp_path / "real")
    result = CliRunner().invoke(main, ["train", "--out", str(tmp_path / "real"), "--resume", "--preset", "cpu-quick"])
    assert result.exit_code == 2 and "holds no run" not in result.output
    assert (
        "--preset cpu-quick with these flags gives category = ''" in result.output
        and "leave --preset out" in result.output
    )
    # and taken when it does (a job script that always passes the same line): the run starts (here: no data)
    same = [
        "train",
        "--out",
        str(tmp_path / "real"),
        "--resume",
        "--preset",
        "paper",
        "--data",
        str(tmp_path / "d"),
        "--category",
        "car",
        "--epochs",
        "3",
    ]  # epochs may change on resume
    result = CliRunner().invoke(main, same)
    assert "--preset" not in result.output and "manifest.json" in result.output, result.output
    result = CliRunner().invoke(
        main,
        [
            "train",
            "--out",
            str(tmp_path / "new"),
            "--preset",
            "cpu-quick",
            "--config",
            str(tmp_path / "real" / "config.json"),
        ],
    )
    assert result.exit_code == 2 and "--preset and --config both give the settings to start from" in result.output


def test_resolve_config_gives_the_python_api_the_cli_rules(tmp_path):
    """The base config (preset, config file, or the saved run on resume) with the
    overrides, and the refusals, as ``nemopose train`` has them."""
    from nemopose.engine.config import SettingsConflict, resolve_config

    data = str(tmp_path / "d")
    assert resolve_config(tmp_path / "new", overrides={"data": data, "category": "car"}) == replace(
        PRESETS["paper"], data=data, category="car"
    )
    assert resolve_config(tmp_path / "new", preset="cpu-quick", overrides={"epochs": 3}) == replace(
        PRESETS["cpu-quick"], epochs=3
    )
    saved = replace(PRESETS["cpu-quick"], data=data, category="car")
    save_config(saved, tmp_path / "run")
    # on resume the saved run is the base; without resume the preset is
    assert resolve_config(tmp_path / "run", resume=True, overrides={"epochs": 5}) == replace(saved, epochs=5)
    assert resolve_config(tmp_path / "run", preset="cpu-quick", overrides={"data": data, "category": "car"}) == saved
    assert resolve_config(
        tmp_path / "run", preset="cpu-quick", resume=True, overrides={"data": data, "category": "car", "epochs": 9}
    ) == replace(saved, epochs=9)
    assert resolve_config(tmp_path / "x", config_file=tmp_path / "run" / "config.json") == saved
    with pytest.raises(SettingsConflict, match="--preset paper with these flags gives backbone = 'resnet50', but"):
        resolve_config(tmp_path / "run", preset="paper", resume=True, overrides={"data": data, "category": "car"})
    with pytest.raises(SettingsConflict, match="--preset and --config both give the settings to start from"):
        resolve_config(tmp_path / "x", preset="paper", config_file=tmp_path / "run" / "config.json")
    with pytest.raises(ConfigError, match="holds no run to resume"):
        resolve_config(tmp_path / "ghost", resume=True)
    # a resume into an empty folder starts from the preset, with the data given
    started = resolve_config(tmp_path / "ghost", resume=True, overrides={"data": data})
    assert started == replace(PRESETS["paper"], data=data)
    with pytest.raises(
        ConfigError, match="unknown preset 'fast'; known presets: cpu-quick, gpu-quick, no-contrastive, paper, release"
    ):
        resolve_config(tmp_path / "x", preset="fast")


def test_a_max_steps_kept_from_an_earlier_resume_does_not_silently_cap_new_epochs(tmp_path):
    """Issue 28: `train --resume --max-steps 5`, later `train --resume --epochs 9`: the kept
    max_steps stopped the run at once ("nothing to do", exit 0)."""
    from nemopose.engine.config import SettingsConflict, resolve_config

    saved = replace(PRESETS["cpu-quick"], data=str(tmp_path / "d"), category="car", max_steps=5)
    save_config(saved, tmp_path / "run")
    with pytest.raises(
        SettingsConflict, match=r"--epochs 9: the run in .*config.json keeps max_steps = 5 \(--max-steps\)"
    ):
        resolve_config(tmp_path / "run", resume=True, overrides={"epochs": 9})
    assert resolve_config(tmp_path / "run", resume=True, overrides={"epochs": 9, "max_steps": 0}).max_steps == 0
    assert resolve_config(tmp_path / "run", resume=True, overrides={"epochs": 9, "max_steps": 50}).max_steps == 50
    assert resolve_config(tmp_path / "run", resume=True, overrides={"max_steps": 7}) == replace(saved, max_steps=7)
    assert resolve_config(tmp_path / "run", resume=True) == saved  # the same run goes on as it was
    result = CliRunner().invoke(main, ["train", "--out", str(tmp_path / "run"), "--resume", "--epochs", "9"])
    assert result.exit_code == 2 and "give --max-steps too (0: no limit, train every epoch)" in result.output


# -- learning-rate schedules ----------------------------------------------------------------


def test_constant_schedule():
    cfg = TrainConfig(lr=3e-4)
    assert [learning_rate(cfg, s, 10, 1000) for s in (0, 5, 999)] == [3e-4] * 3


def test_step_schedule_compounds_at_the_milestones():
    cfg = TrainConfig(lr=1e-4, lr_schedule="step", lr_milestones=(2, 4), lr_gamma=0.2)
    spe = 10  # steps per epoch
    expected = {0: 1e-4, 19: 1e-4, 20: 2e-5, 39: 2e-5, 40: 4e-6, 95: 4e-6}
    for step, lr in expected.items():
        assert learning_rate(cfg, step, spe, 100) == pytest.approx(lr, rel=1e-12), step
    # three milestones compound to gamma ** 3
    cfg3 = replace(cfg, lr_milestones=(1, 2, 3), lr_gamma=0.5)
    assert learning_rate(cfg3, 30, spe, 100) == pytest.approx(1e-4 * 0.125)


def test_cosine_schedule_hand_values():
    cfg = TrainConfig(lr=1e-3, lr_min=1e-5, lr_schedule="cosine")
    total = 200
    assert learning_rate(cfg, 0, 10, total) == pytest.approx(1e-3)
    assert learning_rate(cfg, 100, 10, total) == pytest.approx(1e-5 + (1e-3 - 1e-5) * 0.5)
    assert learning_rate(cfg, 50, 10, total) == pytest.approx(1e-5 + (1e-3 - 1e-5) * 0.5 * (1 + math.cos(math.pi / 4)))
    assert learning_rate(cfg, 200, 10, total) == pytest.approx(1e-5)
    lrs = [learning_rate(cfg, s, 10, total) for s in range(total)]
    assert all(a >= b for a, b in zip(lrs, lrs[1:]))
    with pytest.raises(ValueError):
        learning_rate(cfg, -1, 10, total)


def test_ctrl_c_says_how_to_continue(tmp_path, monkeypatch):
    import nemopose.engine.trainer as trainer_module

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(trainer_module, "train", interrupted)
    args = [
        "train",
        "--preset",
        "cpu-quick",
        "--data",
        str(tmp_path),
        "--category",
        "car",
        "--out",
        str(tmp_path / "run"),
    ]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 130 and "Traceback" not in result.output
    assert "Interrupted. Finished work is kept: run the same command again to continue it" in result.output
    assert "add --resume" in result.output


def test_category_and_split_names_that_lead_out_of_the_dataset_are_refused(tmp_path):
    with pytest.raises(ConfigError, match=r"TrainConfig.category \(--category\): '../../x' is not a category"):
        TrainConfig(category="../../x")
    with pytest.raises(ConfigError, match=r"TrainConfig.split \(--split\): 'a/b' is not"):
        TrainConfig(split="a/b")
    (tmp_path / "config.json").write_text('{"category": "/etc"}')
    with pytest.raises(ConfigError, match=r"config.json: TrainConfig.category .*'/etc' is not"):
        load_config(tmp_path / "config.json")
