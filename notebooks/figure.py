"""Write the k-th figure (1-based) of an executed notebook to a PNG:
`python notebooks/figure.py notebooks/01_quickstart.ipynb 1 docs/notebooks/01_quickstart.png`."""

import base64
import sys

import nbformat


def figure(notebook, k, out):
    nb = nbformat.read(notebook, as_version=4)
    images = [o["data"]["image/png"] for c in nb.cells if c.cell_type == "code"
              for o in c.get("outputs", []) if "image/png" in o.get("data", {})]
    if not 1 <= k <= len(images):
        raise SystemExit(f"{notebook} has {len(images)} figures, asked for figure {k}")
    with open(out, "wb") as f:
        f.write(base64.b64decode(images[k - 1]))


if __name__ == "__main__":
    figure(sys.argv[1], int(sys.argv[2]), sys.argv[3])
