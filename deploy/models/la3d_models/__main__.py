"""`python -m la3d_models --config models.toml [--check]`: loads every model the file names,
then serves them (or, with --check, exits 0 once all have loaded). A model that cannot load
stops the start with its name, its architecture, its weights and why."""

from __future__ import annotations

import argparse
import sys

from . import config


def build(spec):
    if spec.architecture in ("moge-1", "moge-2"):
        from .moge import MoGeServed

        return MoGeServed(spec)
    if spec.architecture == "depth-pro":
        from .depth_pro import DepthProServed

        return DepthProServed(spec)
    if spec.architecture.startswith("sam-"):
        from .sam import SamServed

        return SamServed(spec)
    if spec.architecture == "owlv2":
        from .owlv2 import Owlv2Served

        return Owlv2Served(spec)
    if spec.architecture == "loftr":
        from .loftr import LoftrServed

        return LoftrServed(spec)
    if spec.architecture in ("sd-x4-upscaler", "instruct-pix2pix", "shap-e"):
        from .diffusion import DiffusionServed

        return DiffusionServed(spec)
    raise config.ConfigError(f"model {spec.name!r}: no server for {spec.architecture}")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="la3d_models", description=__doc__)
    p.add_argument("--config", required=True, help="the models file (TOML)")
    p.add_argument("--check", action="store_true", help="load every model, then exit")
    p.add_argument("--http-port", type=int, help="overrides [server] http_port")
    return p


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    # KServe parses the command line of its own when it is imported (and takes `--config`
    # for its `--configure_logging`): it gets none of ours.
    sys.argv = sys.argv[:1]
    try:
        cfg = config.load(args.config)
    except config.ConfigError as e:
        print(f"la3d_models: {e}", file=sys.stderr)
        return 2
    models = []
    for spec in cfg.models:
        try:
            model = build(spec)
            model.load()
        except Exception as e:  # any loader's failure, named
            print(
                f"la3d_models: model {spec.name!r} ({spec.architecture}, weights {spec.weights!r}, "
                f"on {spec.device}): cannot load: {type(e).__name__}: {e}",
                file=sys.stderr,
            )
            return 3
        print(f"la3d_models: loaded {spec.name!r} ({spec.architecture}, {spec.capability})", flush=True)
        models.append(model)
    if args.check:
        return 0
    from kserve import ModelServer

    port = args.http_port if args.http_port is not None else cfg.http_port
    ModelServer(http_port=port, enable_grpc=False, workers=1).start(models)
    return 0


if __name__ == "__main__":
    sys.exit(main())
