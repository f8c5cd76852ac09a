"""The demo's pipeline end to end at a tiny size (the CI smoke test of ``nemopose demo``)."""

import json
import re
import shutil

import pytest
from click.testing import CliRunner

from nemopose.cli import main


def _cells(markdown: str, row: str) -> list[float]:
    line = next(line for line in markdown.splitlines() if line.startswith(f"| {row} |"))
    return [float(c) for c in re.findall(r"\|\s*([0-9.]+)\s*(?=\|)", line)]


def test_demo_smoke_produces_tables_with_numbers_in_range(tmp_path):
    out = tmp_path / "demo"
    demo = ["demo", "--preset", "smoke", "--out", str(out), "--device", "cpu"]
    result = CliRunner().invoke(main, [*demo, "--paper-rows"])
    assert result.exit_code == 0, result.output
    text = (out / "results.md").read_text()
    results = json.loads((out / "results.json").read_text())
    models = ("Res18-Specific", "StarMap", "NeMo", "NeMo-MultiCuboid", "NeMo-SingleCuboid")
    table1 = text.split("## Table 1")[1].split("\n\n|")[1].split("\n\n")[0]  # its first table (then occluders)
    rows = [line.split("|")[1].strip() for line in ("|" + table1).splitlines() if line.startswith("|")]
    assert [r for r in rows if r in models] == list(models)  # the paper's order
    for model in models:
        # Table 1: 12 cells (Acc pi/6, Acc pi/18, MedErr at L0-L3); Table 3: 6 cells
        cells = _cells(text.split("## Table 3")[0], model)
        assert len(cells) == 12
        assert all(0 <= c <= 100 for c in cells[:8]) and all(0 <= c <= 180 for c in cells[8:])
        assert len(_cells(text.split("## Table 3")[1], model)) == 6
        for split in ("test", "test_L1", "test_L2", "test_L3"):
            mean = results["table1"][model][split]["mean"]
            assert mean["count"] == 4 and 0 <= mean["acc_pi_6"] <= 1
        assert (
            results["table3"][model]["test_seen"]["mean"]["count"]
            + results["table3"][model]["test_unseen"]["mean"]["count"]
            == 4
        )
    # each NeMo model's and StarMap's gap to the classifier, with its paired interval, per table column
    assert "## How sure these gaps are" in text
    for table, key, splits in (
        ("Table 1", "table1", ("test", "test_L1", "test_L2", "test_L3")),
        ("Table 3", "table3", ("test_seen", "test_unseen")),
    ):
        assert sorted(results["differences"][table]) == sorted(models[1:])
        for model in models[1:]:
            gaps = results["differences"][table][model]
            assert sorted(gaps) == sorted(splits)
            for split, gap in gaps.items():
                nemo, baseline = (results[key][m][split]["mean"] for m in (model, "Res18-Specific"))
                assert gap["count"] == nemo["count"]
                assert gap["difference"] == pytest.approx(nemo["acc_pi_6"] - baseline["acc_pi_6"])
                if gap["count"] >= 2:
                    assert gap["low"] <= gap["difference"] <= gap["high"]
    assert list((out / "figures").glob("*.png"))
    # NeMo's occluder localisation is measured at L1-L3 (the baseline has no occluder map)
    occluder = text.split("Occluder localisation at L1-L3")[1].split("\n## ")[0]
    assert _cells(occluder, "NeMo-MultiCuboid") and "| Res18-Specific |" not in occluder
    assert 0 <= results["table1"]["NeMo-MultiCuboid"]["test_L2"]["mean"]["occluder"]["clutter_wins_gt"] <= 1
    # the smoke preset fine-tunes SingleCuboid and NeMo (CAD) from the MultiCuboid backbone of the same split
    for suffix in ("", "-seen"):
        for mesh in ("single_cuboid", "cad"):
            config = json.loads((out / "runs" / "car" / f"nemo-{mesh}{suffix}" / "config.json").read_text())
            assert config["init_from"] == str(out / "runs" / "car" / f"nemo-multi_cuboid{suffix}")
            assert config["mesh_type"] == mesh
        # StarMap is trained as long as the classifier (epochs x images), in its own batches
        starmap = json.loads((out / "runs" / f"starmap{suffix}" / "starmap" / "config.json").read_text())
        classifier = json.loads((out / "runs" / f"baseline{suffix}" / "car" / "config.json").read_text())
        assert starmap["mode"] == "starmap" and starmap["data"] == classifier["data"]
        assert {k: starmap[k] for k in ("epochs", "split")} == {k: classifier[k] for k in ("epochs", "split")}
        assert starmap["batch_size"] == 4 and starmap["alignment"] == "ransac"
        assert starmap["canonical_scale"] == "per_axis"
    assert "fine-tuned for 1 epoch(s) from the MultiCuboid backbone" in text
    assert "master seed 0 (benchmark draw and training runs)" in text
    # the preset's caveat is printed with its tables
    assert "**Note:** Toy sizes: these numbers only show that the pipeline runs." in text

    # a rerun reuses every finished stage
    again = CliRunner().invoke(main, [*demo, "--paper-rows"])
    assert again.exit_code == 0, again.output
    stage_lines = [line for line in again.output.splitlines() if line.startswith("[")]
    assert stage_lines and all(line.endswith("done earlier, reused") for line in stage_lines)

    # a stage whose outputs were deleted runs again, and only that one
    shutil.rmtree(out / "eval" / "baseline")
    redo = CliRunner().invoke(main, [*demo, "--paper-rows"])
    assert redo.exit_code == 0, redo.output
    ran = [line for line in redo.output.splitlines() if line.startswith("[") and line.endswith(" ...")]
    assert len(ran) == 1 and ran[0].endswith("] evaluate Res18-Specific ..."), redo.output
    assert json.loads((out / "results.json").read_text())["table1"] == results["table1"]

    # --ablations reuses all of that and only adds its own evaluations (Tables 4 and 5)
    more = CliRunner().invoke(main, [*demo, "--paper-rows", "--ablations"])
    assert more.exit_code == 0, more.output
    ran = [line for line in more.output.splitlines() if line.startswith("[") and line.endswith(" ...")]
    assert ran and all(" ablation " in line for line in ran)
    text = (out / "results.md").read_text()
    assert "## Table 4" in text and "## Table 5" in text
    for row in ("NeMo w/o outlier", "1 initial poses", "144 initial poses"):
        assert _cells(text.split("## Table 4")[1], row)
    # the row it cannot show (ImageNet weights) is named, not left out silently
    assert "NeMo w/o contrastive (the paper: Acc pi/6 69.7" in text.split("## Table 4")[1].split("## Table 5")[0]
    assert "NeMo w/o contrastive" in json.loads((out / "results.json").read_text())["table4_not_shown"]

    # without --paper-rows: the same stages, reused; the tables hold the cuboid NeMo models and the classifier
    plain = CliRunner().invoke(main, demo)
    assert plain.exit_code == 0, plain.output
    assert all(line.endswith("done earlier, reused") for line in plain.output.splitlines() if line.startswith("["))
    plain_results = json.loads((out / "results.json").read_text())
    assert (
        sorted(plain_results["table1"])
        == sorted(plain_results["table3"])
        == sorted(m for m in models if m not in ("StarMap", "NeMo"))
    )
    assert plain_results["table1"]["NeMo-MultiCuboid"] == results["table1"]["NeMo-MultiCuboid"]
    assert sorted(plain_results["differences"]["Table 1"]) == ["NeMo-MultiCuboid", "NeMo-SingleCuboid"]
    assert "StarMap" not in (out / "results.md").read_text()

    # another seed into the same folder is refused, naming it, before any training
    other = CliRunner().invoke(main, ["demo", "--preset", "smoke", "--out", str(out), "--device", "cpu", "--seed", "5"])
    assert other.exit_code == 1 and "seed: 0 there, 5 now" in other.output and "Traceback" not in other.output

    # a demo folder whose benchmark an earlier generator made (version 1 recorded no version) is not reused
    for marker in [*(out / ".stages").glob("*.json"), out / "data" / "synth_config.json"]:
        recorded = json.loads(marker.read_text())
        (recorded.get("settings", recorded)).pop("generator_version", None)
        marker.write_text(json.dumps(recorded))
    old = CliRunner().invoke(main, ["demo", "--preset", "smoke", "--out", str(out), "--device", "cpu"])
    assert old.exit_code == 1 and "made by generator version 1" in old.output and "use a new --out folder" in old.output


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="needs a machine without CUDA")
def test_demo_without_cuda_refuses_device_cuda_before_any_stage(tmp_path):
    result = CliRunner().invoke(main, ["demo", "--preset", "smoke", "--out", str(tmp_path / "d"), "--device", "cuda"])
    assert result.exit_code != 0 and "CUDA is not available" in result.output
    assert not (tmp_path / "d" / "data").exists()


def test_demo_rejects_contradicting_presets(tmp_path):
    result = CliRunner().invoke(main, ["demo", "--quick", "--preset", "smoke", "--out", str(tmp_path)])
    assert result.exit_code != 0 and "disagree" in result.output


def test_cli_offers_every_demo_preset():
    from nemopose.demo import PRESETS

    (option,) = [p for p in main.commands["demo"].params if p.name == "preset"]
    assert sorted(option.type.choices) == sorted(PRESETS)


def test_long_preset_is_the_default_recipe_trained_longer_and_tested_on_more_images():
    from dataclasses import asdict

    from nemopose.demo import PRESETS

    default, long = asdict(PRESETS["default"]), asdict(PRESETS["long"])
    scaled = {"nemo_epochs": 2, "baseline_epochs": 2, "single_epochs": 2, "seen_epochs": 2, "n_test": 3}
    for name, factor in scaled.items():
        assert long.pop(name) == factor * default.pop(name), name
    assert long == default  # the same benchmark, model and solver otherwise


def _demo_settings_from_cli(monkeypatch, tmp_path, *args):
    """The DemoSettings that ``nemopose demo --preset smoke ARGS`` hands to run_demo."""
    import nemopose.demo as demo

    seen = []
    monkeypatch.setattr(demo, "run_demo", lambda out, settings, **kw: seen.append(settings))
    result = CliRunner().invoke(main, ["demo", "--preset", "smoke", *args, "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    (settings,) = seen
    return settings


def test_demo_seed_repeats_the_whole_experiment_with_another_draw_and_training_seed(tmp_path, monkeypatch):
    from dataclasses import replace

    import nemopose.demo as demo

    settings = _demo_settings_from_cli(monkeypatch, tmp_path, "--seed", "3")
    assert settings == replace(demo.PRESETS["smoke"], seed=3)
    # the seed reaches every training run (the benchmark's SynthConfig takes settings.seed directly)
    nemo = demo._nemo_config(settings, tmp_path, "car", "multi_cuboid", "train", "cpu")
    assert nemo.seed == 3 and demo._baseline_overrides(settings, "train", "cpu")["seed"] == 3
    # without --seed, the preset's own
    assert _demo_settings_from_cli(monkeypatch, tmp_path) == demo.PRESETS["smoke"]
    assert CliRunner().invoke(main, ["demo", "--seed", "-1", "--out", str(tmp_path)]).exit_code != 0


def test_demo_occluder_patches_reach_nemo_and_the_baseline_alike(tmp_path, monkeypatch):
    from dataclasses import replace

    import nemopose.demo as demo

    settings = _demo_settings_from_cli(monkeypatch, tmp_path, "--occluder-patches", "0.3")
    assert settings == replace(demo.PRESETS["smoke"], occluder_patches=0.3)
    for mesh, init_from in (("multi_cuboid", ""), ("single_cuboid", "x.pt")):
        assert demo._nemo_config(settings, tmp_path, "car", mesh, "train", "cpu", init_from).occluder_patches == 0.3
    assert demo._baseline_overrides(settings, "train_seen", "cpu")["occluder_patches"] == 0.3
    assert CliRunner().invoke(main, ["demo", "--occluder-patches", "1.5", "--out", str(tmp_path)]).exit_code != 0


def test_demo_photos_reach_the_benchmark(tmp_path, monkeypatch):
    from dataclasses import replace
    from types import SimpleNamespace

    import nemopose.data.synthetic.generate as generate
    import nemopose.demo as demo

    settings = _demo_settings_from_cli(monkeypatch, tmp_path, "--photos", "bundled")
    assert settings == replace(demo.PRESETS["smoke"], photos="bundled")
    assert demo.PRESETS["default"].photos == ""  # procedural unless asked
    # unused, the field stays out of the settings (so stage markers of earlier releases stay valid)
    assert "photos" not in demo.PRESETS["default"].to_json() and settings.to_json()["photos"] == "bundled"
    made = []
    monkeypatch.setattr(generate, "generate_synthetic", lambda out, config, workers: made.append(config))
    demo._make_benchmark(SimpleNamespace(settings=settings, data=tmp_path / "data"))
    assert made[0].photos == "bundled" and made[0].seed == settings.seed


def test_demo_deterministic_reaches_every_training(tmp_path, monkeypatch):
    import nemopose.demo as demo

    seen = []
    monkeypatch.setattr(demo, "run_demo", lambda out, settings, **kw: seen.append(kw))
    assert (
        CliRunner().invoke(main, ["demo", "--preset", "smoke", "--deterministic", "--out", str(tmp_path)]).exit_code
        == 0
    )
    assert seen[0]["deterministic"] is True
    settings = demo.PRESETS["smoke"]
    for mesh, init_from in (("multi_cuboid", ""), ("single_cuboid", "x.pt")):
        assert demo._nemo_config(settings, tmp_path, "car", mesh, "train", "cuda", init_from, True).deterministic
        assert not demo._nemo_config(settings, tmp_path, "car", mesh, "train", "cuda", init_from).deterministic
    assert demo._baseline_overrides(settings, "train_seen", "cuda", True)["deterministic"] is True


def test_a_smaller_preset_into_a_demo_folder_is_refused_in_the_demos_terms(tmp_path, monkeypatch):
    from nemopose.data.synthetic import generate

    def holds_more(out, config, workers=2, progress=True):
        raise generate.SynthCountsMismatch(f"{out}/car: holds 1200 train images, so --n-train 300 would drop 900")

    monkeypatch.setattr(generate, "generate_synthetic", holds_more)
    result = CliRunner().invoke(main, ["demo", "--quick", "--out", str(tmp_path / "d"), "--device", "cpu"])
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert "holds a larger benchmark, made by another preset; give the demo another --out" in result.output
    assert "--n-train" not in result.output


def test_quick_demo_says_its_models_are_too_briefly_trained(tmp_path, monkeypatch):
    import nemopose.demo as demo

    seen = []
    monkeypatch.setattr(demo, "run_demo", lambda out, settings, **kw: seen.append(kw["note"]))
    for args in (["--quick"], ["--preset", "default"]):
        result = CliRunner().invoke(main, ["demo", *args, "--out", str(tmp_path)])
        assert result.exit_code == 0, result.output
    quick, default = seen
    assert (
        "only 36 NeMo-MultiCuboid steps (the default preset: 375)" in quick and "not how the methods compare" in quick
    )
    assert default == ""
