"""`python -m abc_core.train JOB.json`: run (or resume) a training job; `torchrun --nproc-per-node N -m
abc_core.train JOB.json` runs it with DDP."""

import argparse
import json
import logging
import os

from abc_core.train import TrainJob, train


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("job", help="a TrainJob JSON file")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s %(message)s")
    summary = train(TrainJob.load(args.job), progress=not args.no_progress)
    if os.environ.get("RANK", "0") == "0":  # one summary line, rank 0's: every rank's would interleave
        print(json.dumps(summary), flush=True)


if __name__ == "__main__":
    main()
