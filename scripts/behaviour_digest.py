"""Run every stage of scripts/digest.toml in a fresh workspace and print one SHA-256 per
artefact (logs, datasets, thresholds, model weights, JSON files without their timings), so
two commits can be compared: `python scripts/behaviour_digest.py WORKSPACE > digest.txt`
(give both runs the same WORKSPACE path: the files record it).

A renovation that changes no behaviour prints the same lines before and after."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

RECIPE = Path(__file__).with_name("digest.toml")
# Fields of results.json that are measurements of the machine, not of the method.
TIMINGS = {
    "latency",
    "seconds",
    "elapsed_s",
    "time_s",
    "train_minutes",
    "seconds_per_sample",
    "frames_per_s",
    "started",
    "finished",
}


def _strip(value):
    if isinstance(value, dict):
        return {k: _strip(v) for k, v in value.items() if k not in TIMINGS}
    if isinstance(value, list):
        return [_strip(v) for v in value]
    return value


def _tensor_bytes(value) -> bytes:
    """The tensors and numbers of a checkpoint (not its timings), in key order."""
    import torch

    if isinstance(value, torch.Tensor):
        return value.detach().cpu().contiguous().numpy().tobytes()
    if isinstance(value, dict):
        keep = sorted(k for k in value if k not in TIMINGS)
        return b"".join(str(k).encode() + _tensor_bytes(value[k]) for k in keep)
    if isinstance(value, list | tuple):
        return b"".join(_tensor_bytes(v) for v in value)
    return repr(value).encode() if isinstance(value, int | str | bool) else b""


def _file_digest(path: Path) -> str:
    if path.suffix == ".json":
        data = json.dumps(_strip(json.loads(path.read_text())), sort_keys=True).encode()
    elif path.suffix == ".pt":
        import torch

        data = _tensor_bytes(torch.load(path, map_location="cpu", weights_only=True))
    else:
        data = path.read_bytes()
    return hashlib.sha256(data).hexdigest()[:16]


def _tree_digest(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(q for q in root.rglob("*") if q.is_file()):
        h.update(str(p.relative_to(root)).encode())
        h.update(_file_digest(p).encode())
    return h.hexdigest()[:16]


def main(workspace: str) -> None:
    ws = Path(workspace)
    if ws.exists():
        raise SystemExit(f"{ws} exists: the digest wants a fresh workspace")
    cmd = ["bevbuild", "--workspace", str(ws), "--pipeline", str(RECIPE), "run"]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    for sub in ["logs", "bev"]:
        for item in sorted((ws / sub).iterdir()):
            if item.name.startswith("."):
                continue
            digest = _tree_digest(item) if item.is_dir() else _file_digest(item)
            print(f"{sub}/{item.name} {digest}")
    for item in sorted(ws.rglob("*")):
        rel = item.relative_to(ws)
        if rel.parts[0] in {"logs", "bev"} or rel.parts[0].startswith(".") or not item.is_file():
            continue
        if item.suffix in {".json", ".npz", ".pt", ".parquet"}:
            print(f"{rel} {_file_digest(item)}")


if __name__ == "__main__":
    main(sys.argv[1])
