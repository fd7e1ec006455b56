"""docker/: the compose file's service commands parse with the real CLI and agree on the run."""

from __future__ import annotations

from pathlib import Path

import yaml

from swarmslam.common.cli.main import build_parser
from swarmslam.common.cli.options import config_from_args

ROOT = Path(__file__).resolve().parents[1]


def test_compose_commands_parse_and_agree():
    compose = yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())
    services = compose["services"]
    assert services["router"]["image"].startswith("eclipse/zenoh:")
    parser = build_parser()
    configs = {}
    for name, svc in services.items():
        if name == "router":
            continue
        args = parser.parse_args(svc["command"])
        assert args.mode == "client" and args.connect == ["tcp/router:7447"], name
        configs[name] = config_from_args(args).to_dict()
    assert set(configs) == {"sim", "pose-filter", "mapper", "evaluator", "recorder"}
    first = next(iter(configs.values()))
    assert all(c == first for c in configs.values()), "every service must run the same configuration"


def test_dockerfile_copies_what_the_package_needs():
    text = (ROOT / "docker" / "Dockerfile").read_text()
    for path in ("pyproject.toml", "common", "services"):
        assert f"COPY {path}" in text and (ROOT / path).exists()
    assert 'ENTRYPOINT ["swarmslam"]' in text
