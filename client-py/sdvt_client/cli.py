"""`sdvt-eval`: evaluate the served model on a Meta-World split and write JSON, markdown and a
composition heatmap.

    sdvt-eval --server 127.0.0.1:50051 --benchmark ML10 --split test --variants 50 \\
        --protocol paper --workers 2 --out runs/eval
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from .errors import SdvtError
from .evaluate import METAWORLD_V3, PAPER, evaluate


def parse_variants(text: str) -> list[int]:
    """`50` -> the first 50 variants; `0,3,7` or `0-9` -> those indices."""
    if text.isdigit():
        return list(range(int(text)))
    out: list[int] = []
    for part in text.split(","):
        if "-" in part:
            a, b = part.split("-", 1)
            out.extend(range(int(a), int(b) + 1))
        else:
            out.append(int(part))
    return out


def main(argv: list[str] | None = None) -> int:
    summary = " ".join(__doc__.split("\n\n")[0].split())  # the whole first paragraph
    parser = argparse.ArgumentParser(prog="sdvt-eval", description=summary)
    parser.add_argument("--server", help="gRPC address (default: $SDVT_SERVER, else 127.0.0.1:50051)")
    parser.add_argument("--model", help="model id (default: the server's only model)")
    parser.add_argument("--benchmark", default=None, help="ML10, ML45 or ML1/<task> (default: the model's own)")
    parser.add_argument("--split", default="test", choices=["train", "test", "all"])
    parser.add_argument("--tasks", help="comma-separated task names (default: every task of the split)")
    parser.add_argument("--variants", default="50", help="N (the first N), or a list like 0,3,7 or 0-9 (default 50)")
    parser.add_argument("--protocol", default=PAPER, choices=[PAPER, METAWORLD_V3])
    parser.add_argument("--n-roll", type=int, default=None, help="paper: rollouts per trial (default: the model's own)")
    parser.add_argument("--deterministic", action="store_true", help="act with the policy mean")
    parser.add_argument("--seed", type=int, default=0, help="meta-episode index in the session seed")
    parser.add_argument("--workers", type=int, default=None, help="local processes (default: one per CPU)")
    parser.add_argument("--ray-address", default=None, help="run trials on Ray (`local` starts one here)")
    parser.add_argument("--adaptation-episodes", type=int, default=10, help="metaworld-v3: per goal")
    parser.add_argument("--evaluation-episodes", type=int, default=3, help="metaworld-v3: per goal, end on success")
    parser.add_argument("--mcap-dir", type=Path, default=None, help="log every trial to an MCAP file here")
    parser.add_argument("--out", type=Path, default=Path("runs/eval"), help="output folder (default runs/eval)")
    parser.add_argument("--tls-ca", type=Path, help="TLS, trusting this CA file (default: $SDVT_TLS_CA)")
    parser.add_argument("--tls-client-cert", type=Path, help="mutual TLS: this certificate chain (PEM)")
    parser.add_argument("--tls-client-key", type=Path, help="mutual TLS: the key of --tls-client-cert (PEM)")
    args = parser.parse_args(argv)
    # Through the environment, as the token: every worker's client reads it (tls_credentials).
    for variable, value in [
        ("SDVT_TLS_CA", args.tls_ca),
        ("SDVT_TLS_CLIENT_CERT", args.tls_client_cert),
        ("SDVT_TLS_CLIENT_KEY", args.tls_client_key),
    ]:
        if value is not None:
            os.environ[variable] = str(value)
    try:
        table = evaluate(
            args.benchmark,
            args.split,
            parse_variants(args.variants),
            args.protocol,
            args.deterministic,
            args.seed,
            args.workers,
            args.ray_address,
            server=args.server,
            model=args.model,
            tasks=args.tasks.split(",") if args.tasks else None,
            n_roll=args.n_roll,
            adaptation_episodes=args.adaptation_episodes,
            evaluation_episodes=args.evaluation_episodes,
            mcap_dir=args.mcap_dir,
        )
    except (SdvtError, ValueError) as error:
        print(f"sdvt-eval: {error}", file=sys.stderr)
        return 2
    paths = table.save(args.out)
    print(table.markdown())
    for kind, path in paths.items():
        print(f"{kind}: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
