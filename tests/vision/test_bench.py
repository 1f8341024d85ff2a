"""``cell bench vision`` on the synthetic belt: JSON keys and plausible figures."""
from __future__ import annotations

import json

from cell.vision.bench import run_bench, to_json
from cell.vision.detect_classical import ClassicalConfig, ClassicalDetector
from cell.vision.synth import SynthFeed


def test_bench_json_keys_and_scores():
    feed = SynthFeed(fps=15.0, speed_mm_s=300.0, seed=3)
    r = run_bench(feed, ClassicalDetector(ClassicalConfig(model="none")), seconds=4.0)
    j = json.loads(to_json(r))
    for k in ("fps", "latency_ms", "drops", "precision", "recall", "class_accuracy",
              "position_error_mm"):
        assert k in j
    assert set(j["latency_ms"]) >= {"p50", "p99"}
    assert set(j["position_error_mm"]) == {"p50", "p95"}
    assert set(j["stages_ms"]) == {"grab", "pre", "infer", "post"}
    assert j["frames"] + j["drops"] == 60
    # Plain synthetic objects: found and placed well; no model → every label is "other".
    assert j["precision"] > 0.95 and j["recall"] > 0.9
    assert j["objects"]["tp"] >= 2 and j["position_error_mm"]["p95"] < 2.0


def test_cli_registers_bench():
    import argparse

    from cell.vision.cli import register_bench

    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="b")
    register_bench(sub)
    args = p.parse_args(["vision", "--source", "synth", "--detector", "onnx", "--seconds", "3",
                         "--json"])
    assert args.func is not None and args.detector == "onnx" and args.json
