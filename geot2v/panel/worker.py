"""Child-process entry point of the local executor: one clip, job description on stdin."""

import json
import sys

from geot2v.panel.run import profile_one


def main() -> int:
    job = json.loads(sys.stdin.read())
    res = profile_one(job["row"], job["preset"], job["clip_dir"], job.get("weights_dir"), job.get("camera"),
                      until=job.get("until"))
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
