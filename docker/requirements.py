"""Print the project's requirements from pyproject.toml, one per line (the image installs them
before it copies the sources, so an edit of the sources does not reinstall them).

    python docker/requirements.py pyproject.toml          # the dependencies
    python docker/requirements.py pyproject.toml train    # the `train` extra
"""

import sys
import tomllib

with open(sys.argv[1], "rb") as f:
    project = tomllib.load(f)["project"]
reqs = project["optional-dependencies"][sys.argv[2]] if len(sys.argv) > 2 else project["dependencies"]
print("\n".join(reqs))
