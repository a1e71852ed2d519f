"""Writes deploy/k8s/prometheusrule.yaml, the Prometheus Operator's copy of deploy/prometheus/alerts.yml.

    python deploy/prometheus/prometheusrule.py           # regenerate after editing alerts.yml
    python deploy/prometheus/prometheusrule.py --check   # exit 1 when the committed copy differs

The rule groups are copied unchanged, so standalone Prometheus and the Operator evaluate the same rules.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[2]
SOURCE = ROOT / "deploy" / "prometheus" / "alerts.yml"
TARGET = ROOT / "deploy" / "k8s" / "prometheusrule.yaml"
HEADER = (
    "# Generated from deploy/prometheus/alerts.yml by deploy/prometheus/prometheusrule.py; do not edit.\n"
    "# Its `release` label must match the Prometheus resource's ruleSelector; adjust it to your install.\n"
)


class _Dumper(yaml.SafeDumper):
    """Multi-line PromQL as literal blocks, so the generated file reads like the source."""


def _str(dumper: yaml.SafeDumper, value: str) -> yaml.ScalarNode:
    return dumper.represent_scalar("tag:yaml.org,2002:str", value, style="|" if "\n" in value else None)


_Dumper.add_representer(str, _str)


def render(source: Path = SOURCE) -> str:
    """The PrometheusRule manifest for the rule groups of ``source``."""
    groups = yaml.safe_load(source.read_text())["groups"]
    doc = {
        "apiVersion": "monitoring.coreos.com/v1",
        "kind": "PrometheusRule",
        "metadata": {
            "name": "corrmamba",
            "labels": {"app.kubernetes.io/name": "corrmamba", "release": "kube-prometheus-stack"},
        },
        "spec": {"groups": groups},
    }
    return HEADER + yaml.dump(doc, Dumper=_Dumper, sort_keys=False, width=120)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="compare instead of writing")
    args = parser.parse_args(argv)
    text = render()
    if args.check:
        if not TARGET.exists() or TARGET.read_text() != text:
            print(f"{TARGET.relative_to(ROOT)} is stale: run python {Path(__file__).relative_to(ROOT)}",
                  file=sys.stderr)
            return 1
        return 0
    TARGET.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
