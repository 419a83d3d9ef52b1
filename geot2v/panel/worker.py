"""Child-process entry point of the local executor: one pack of clips, job description on stdin."""

import json
import logging
import sys

from geot2v.panel.run import profile_rows


def main() -> int:
    # progress and warnings go to stderr, which the local executor keeps as RUN/logs/worker-*.log
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    job = json.loads(sys.stdin.read())
    res = profile_rows(job["rows"], job["preset"], job["clip_dirs"], job.get("weights_dir"), job.get("camera"),
                       until=job.get("until"))
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
