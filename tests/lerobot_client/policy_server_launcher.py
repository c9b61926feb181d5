"""Runs LeRobot 0.6.1's own policy server (lerobot.async_inference.policy_server.serve,
unmodified) with the two load-time patches of lerobot_offline.py applied first, so it
can serve this repo's small pi0 / pi0.5 directories offline:

    .venv-lerobot/bin/python tests/lerobot_client/policy_server_launcher.py \
        [--tokenizer tests/fixtures/lerobot/tokenizer.json] -- \
        --host=127.0.0.1 --port=8080 --fps=30 --inference_latency=0 --obs_queue_timeout=1

Everything after `--` is the policy server's own command line (draccus). The server
writes its log file under ./logs/ of its working directory (LeRobot's get_logger):
start it from a scratch directory. `--torch-threads N` sets torch's intra-op threads.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
DEFAULT_TOKENIZER = REPO / "tests" / "fixtures" / "lerobot" / "tokenizer.json"


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    ours, theirs = (argv[: argv.index("--")], argv[argv.index("--") + 1:]) if "--" in argv else ([], argv)
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tokenizer", default=str(DEFAULT_TOKENIZER),
                   help="tokenizer.json for policies whose directory has none")
    p.add_argument("--torch-threads", type=int, default=0)
    args = p.parse_args(ours)

    sys.path.insert(0, str(HERE))
    import lerobot_offline

    lerobot_offline.apply_all(args.tokenizer)
    if args.torch_threads:
        import torch

        torch.set_num_threads(args.torch_threads)

    from lerobot.async_inference import policy_server

    sys.argv = [policy_server.__file__, *theirs]
    policy_server.serve()


if __name__ == "__main__":
    main()
