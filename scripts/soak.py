#!/usr/bin/env python3
"""Kill -9 soak: runs a calico command uninterrupted once (the reference), then again with SIGKILL at seeded random
moments and a resume after each kill, and checks that what the killed run finally leaves equals the reference.

    scripts/soak.py [--xtask target/debug/xtask] [--work /tmp/calico-soak] [--kills 20] [--seed 0]
                    [--commands pool,pretrain,finetune,table] [--threads 2]

Per command (all on the built-in synthetic world, `data/synthetic`, made by the first one that needs it):

- `pool`      `xtask pool --root data/synthetic --cache C`, rerun as is (finished keyframes are reused).
- `pretrain`  the default `xtask pretrain --run R`, resumed with `xtask pretrain --resume R`.
- `finetune`  the default `xtask finetune --init <the reference pre-training> --out R`, resumed with `--resume R`.
- `table`     `xtask table --quick --out T --rows rand-l,prc`, rerun as is (finished cells are reused).

After every kill, before the resume, the folder is checked for partial files a reader would take for finished
ones: every `*.json` parses, every `*.safetensors` has a whole safetensors header whose tensors fill the file,
every line of every `*.jsonl` parses, and no `.tmp` file of an atomic write is left under a final name. At the
end every file of the reference is compared with the killed run's: byte for byte (checkpoints, region ids, TOML,
plots), JSON with wall-clock fields (`*_s`, `*_per_s`, `unix_time_s` among them) and the fields that say what this
attempt did (a resumed run's `start_step`, `pooled`) left out and the run folder's own path replaced by the
reference's, and TensorBoard event files (`events.out.tfevents.*`) record by record, decoded, without the events'
`wall_time` and without the scalars of wall-clock tags (`train/step_s`, `train/frames_per_s`).

Then one attempt with a full disk (every file limited to half the size of the reference's largest, through
RLIMIT_FSIZE): it must stop with an error naming the failed write and leave no partial file; the resume after it
must still end identical to the reference.

Halfway through the kills, one resume runs on the interrupted run's folder made read-only (bind-mounted read-only
over itself as root, write bits cleared otherwise): it must finish with nothing to write or stop with an error
naming the folder, never panic, and change no file. The finetune soak reads its init from a read-only
pre-training run throughout.

Kill moments are uniform in [0.2 s, max(2 R / kills, min(R, 60 s))] after each attempt starts, R the reference's
wall time, so that they land all along the run (startup, world generation, steps, checkpoint writes,
evaluation, exports) and an attempt still gets past a stage that is only kept when it finishes. Prints one line per kill and a summary
line per command; writes `<work>/soak.json`; exits 1 on any difference or partial file.
"""

import argparse
import contextlib
import json
import os
import random
import resource
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
VOLATILE_SUFFIXES = ("_s", "_per_s")
# What a resumed attempt did rather than what the run holds: its start step, how many keyframes it pooled or
# found cached, and the pooling statistics of the keyframes it computed (`*_computed_frames`).
VOLATILE_KEYS = {"start_step", "pooled", "computed", "cached"}
VOLATILE_PARTS = ("_computed_frames", "pool_ms_")


def commands(work: Path, ref_pretrain: Path):
    """name -> (fresh(folder), resume(folder), folder name)."""
    world = "data/synthetic"
    return {
        "pool": (
            lambda d: ["pool", "--root", world, "--version", "v1.0-trainval", "--cache", str(d)],
            lambda d: ["pool", "--root", world, "--version", "v1.0-trainval", "--cache", str(d)],
        ),
        "pretrain": (
            lambda d: ["pretrain", "--run", str(d)],
            lambda d: ["pretrain", "--resume", str(d)],
        ),
        "finetune": (
            lambda d: ["finetune", "--init", str(ref_pretrain), "--out", str(d)],
            lambda d: ["finetune", "--resume", str(d)],
        ),
        "table": (
            lambda d: ["table", "--quick", "--rows", "rand-l,prc", "--out", str(d)],
            lambda d: ["table", "--quick", "--rows", "rand-l,prc", "--out", str(d)],
        ),
    }


def start(xtask, args, log, threads, file_limit=None):
    env = dict(os.environ, CANDLE_NUM_THREADS=str(threads), RAYON_NUM_THREADS=str(threads), RUST_BACKTRACE="0")

    def limit():
        # A full disk, as a process sees it: writes past `file_limit` bytes fail with EFBIG (SIGXFSZ ignored).
        if file_limit is not None:
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            resource.setrlimit(resource.RLIMIT_FSIZE, (file_limit, file_limit))

    return subprocess.Popen(
        [xtask, *args], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True,
        preexec_fn=limit,
    )


def disk_full(xtask, args, work, name, threads, limit, folder):
    """Runs `args` with files limited to `limit` bytes: it must fail, with an error that names a file of
    `folder` and says why."""
    out = work / f"{name}.disk-full.log"
    with open(out, "w") as log:
        rc = start(xtask, args, log, threads, file_limit=limit).wait()
    text = out.read_text()
    named = "File too large" in text and str(folder) in text
    return {"exit_code": rc, "error_names_the_failed_write": named and rc != 0,
            "last_lines": text.strip().splitlines()[-3:]}


def tree_digest(folder: Path):
    """Every file under `folder` with its bytes, for checking that an attempt changed nothing."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


class ReadOnly:
    """`folder` made read-only for the `with` block: bind-mounted read-only over itself when this process is
    root (root ignores file modes; needs CAP_SYS_ADMIN), its write bits cleared otherwise."""

    def __init__(self, folder: Path):
        self.folder = folder

    def __enter__(self):
        if os.geteuid() == 0:
            subprocess.run(["mount", "--bind", str(self.folder), str(self.folder)], check=True)
            subprocess.run(["mount", "-o", "remount,bind,ro", str(self.folder)], check=True)
        else:
            subprocess.run(["chmod", "-R", "a-w", str(self.folder)], check=True)
        return self

    def __exit__(self, *exc):
        if os.geteuid() == 0:
            subprocess.run(["umount", str(self.folder)], check=True)
        else:
            subprocess.run(["chmod", "-R", "u+w", str(self.folder)], check=True)


def read_only_attempt(xtask, args, work, name, threads, folder):
    """Runs `args` on `folder` made read-only: it must either finish with nothing to write or stop with an error
    that names a path of `folder` and says it is read-only, never panic, and leave every file as it was."""
    out = work / f"{name}.read-only.log"
    before = tree_digest(folder)
    with ReadOnly(folder), open(out, "w") as log:
        rc = start(xtask, args, log, threads).wait()
    text = out.read_text()
    refused = rc != 0 and str(folder) in text and ("Read-only file system" in text or "Permission denied" in text)
    return {"exit_code": rc, "panicked": "panicked" in text, "unchanged": tree_digest(folder) == before,
            "outcome": "finished" if rc == 0 else ("refused, naming the folder" if refused else "UNCLEAR ERROR"),
            "last_lines": text.strip().splitlines()[-2:]}


def run_to_end(xtask, args, log, threads):
    t0 = time.monotonic()
    p = start(xtask, args, log, threads)
    rc = p.wait()
    if rc != 0:
        raise SystemExit(f"soak: xtask {' '.join(args)} failed with {rc}; see {log.name}")
    return time.monotonic() - t0


def safetensors_whole(path: Path):
    data = path.read_bytes()
    if len(data) < 8:
        return "shorter than the 8-byte header length"
    (n,) = struct.unpack("<Q", data[:8])
    if 8 + n > len(data):
        return f"header length {n} runs past the end"
    try:
        header = json.loads(data[8 : 8 + n])
    except ValueError as e:
        return f"header is not JSON: {e}"
    end = max((v["data_offsets"][1] for k, v in header.items() if k != "__metadata__"), default=0)
    if 8 + n + end != len(data):
        return f"tensors end at {8 + n + end}, file has {len(data)} bytes"
    return None


def partial_files(folder: Path):
    bad = []
    for p in sorted(folder.rglob("*")):
        if not p.is_file():
            continue
        why = None
        try:
            if p.suffix == ".json":
                json.loads(p.read_text())
            elif p.suffix == ".jsonl":
                for i, line in enumerate(p.read_text().splitlines()):
                    try:
                        json.loads(line)
                    except ValueError:
                        why = f"line {i + 1} is not JSON"
                        break
            elif p.suffix == ".safetensors":
                why = safetensors_whole(p)
        except (ValueError, OSError) as e:
            why = str(e)
        if why:
            bad.append(f"{p.relative_to(folder)}: {why}")
    return bad


def normalised(value, own: str, ref: str):
    if isinstance(value, dict):
        return {
            k: normalised(v, own, ref)
            for k, v in value.items()
            if not (k.endswith(VOLATILE_SUFFIXES) or k in VOLATILE_KEYS or any(x in k for x in VOLATILE_PARTS))
        }
    if isinstance(value, list):
        return [normalised(v, own, ref) for v in value]
    if isinstance(value, str):
        return value.replace(own, ref)
    return value


def _varint(data: bytes, at: int):
    value = shift = 0
    while data[at] & 0x80:
        value |= (data[at] & 0x7F) << shift
        at, shift = at + 1, shift + 7
    return value | (data[at] << shift), at + 1


def _fields(data: bytes):
    """The (field number, wire type, value) of a protobuf message, in order (values of length-delimited
    fields as bytes, fixed-width ones as raw bytes)."""
    at, out = 0, []
    while at < len(data):
        key, at = _varint(data, at)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, at = _varint(data, at)
        elif wire == 1:
            value, at = data[at : at + 8], at + 8
        elif wire == 2:
            n, at = _varint(data, at)
            value, at = data[at : at + n], at + n
        elif wire == 5:
            value, at = data[at : at + 4], at + 4
        else:
            raise ValueError(f"wire type {wire}")
        out.append((number, wire, value))
    return out


def event_records(path: Path):
    """The events of a TensorBoard event file (TFRecord framing; CRCs are not checked here, the files are
    compared), each as its fields without `wall_time` (Event field 1) and its summary's values (field 5)
    without those whose tag (Value field 1) is a wall-clock one."""
    data, at, events = path.read_bytes(), 0, []
    while at < len(data):
        if at + 12 > len(data):
            raise ValueError(f"truncated record header at byte {at}")
        (n,) = struct.unpack_from("<Q", data, at)
        record = data[at + 12 : at + 12 + n]
        if len(record) != n or at + 16 + n > len(data):
            raise ValueError(f"truncated record at byte {at}")
        at += 16 + n
        kept = []
        for number, wire, value in _fields(record):
            if number == 1:
                continue
            if number == 5:
                values = []
                for _, _, v in _fields(value):
                    tag = next((t for num, _, t in _fields(v) if num == 1), b"").decode()
                    if not tag.endswith(VOLATILE_SUFFIXES):
                        values.append(v)
                value = values
            kept.append((number, wire, value))
        events.append(kept)
    return events


def compare(ref: Path, got: Path):
    diffs = []
    names = {p.relative_to(ref) for p in ref.rglob("*") if p.is_file()}
    names |= {p.relative_to(got) for p in got.rglob("*") if p.is_file()}
    for rel in sorted(names):
        if rel.name == "run.lock" or rel.name.endswith(".log"):
            continue
        a, b = ref / rel, got / rel
        if not a.exists() or not b.exists():
            diffs.append(f"{rel}: only in {'the killed run' if b.exists() else 'the reference'}")
            continue
        if rel.suffix in (".json", ".jsonl"):
            load = (
                (lambda p: [json.loads(line) for line in p.read_text().splitlines()])
                if rel.suffix == ".jsonl"
                else (lambda p: json.loads(p.read_text()))
            )
            if normalised(load(a), str(ref), str(ref)) != normalised(load(b), str(got), str(ref)):
                diffs.append(f"{rel}: values differ")
        elif rel.name.startswith("events.out.tfevents"):
            try:
                if event_records(a) != event_records(b):
                    diffs.append(f"{rel}: events differ")
            except (ValueError, IndexError) as e:
                diffs.append(f"{rel}: {e}")
        elif rel.suffix == ".toml":
            if a.read_text().replace(str(ref), "") != b.read_text().replace(str(got), ""):
                diffs.append(f"{rel}: text differs")
        elif a.read_bytes() != b.read_bytes():
            diffs.append(f"{rel}: bytes differ")
    return diffs


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--xtask", default=str(ROOT / "target/debug/xtask"))
    ap.add_argument("--work", default="/tmp/calico-soak")
    ap.add_argument("--kills", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--commands", default="pool,pretrain,finetune,table")
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    work = Path(a.work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    rng = random.Random(a.seed)
    ref_pretrain = work / "pretrain-ref"
    table = commands(work, ref_pretrain)
    wanted = a.commands.split(",")
    if "finetune" in wanted and "pretrain" not in wanted and not (ref_pretrain / "summary.json").is_file():
        wanted.insert(0, "pretrain")
    report, failed = {}, False
    for name in wanted:
        with ReadOnly(ref_pretrain) if name == "finetune" else contextlib.nullcontext():
            failed |= soak_command(a, work, rng, name, table[name], report)
    (work / "soak.json").write_text(json.dumps(report, indent=2) + "\n")
    sys.exit(1 if failed else 0)


def soak_command(a, work, rng, name, pair, report):
    """One command's soak (the module docstring); returns whether it failed."""
    fresh, resume = pair
    ref, got = work / f"{name}-ref", work / f"{name}-killed"
    log = open(work / f"{name}.log", "w")
    done = work / f"{name}-ref.wall_s"
    if not done.is_file():
        subprocess.run(["rm", "-rf", str(ref)], check=True)
        ref_s = run_to_end(a.xtask, fresh(ref), log, a.threads)
        done.write_text(f"{ref_s}\n")
    ref_s = float(done.read_text())
    subprocess.run(["rm", "-rf", str(got)], check=True)
    kills, partial, finished_early, read_only = 0, [], 0, None
    attempt = 0
    t0 = time.monotonic()
    while kills < a.kills:
        args = fresh(got) if attempt == 0 or not got.exists() else resume(got)
        attempt += 1
        delay = rng.uniform(0.2, max(0.5, 2.0 * ref_s / a.kills, min(ref_s, 60.0)))
        p = start(a.xtask, args, log, a.threads)
        try:
            p.wait(timeout=delay)
            finished_early += 1
            if p.returncode != 0:
                raise SystemExit(f"soak: {name} attempt {attempt} failed with {p.returncode}; see {log.name}")
            # It finished before the kill: start over from an empty folder so that kills keep landing.
            print(f"{name}: attempt {attempt} finished within {delay:.1f} s; starting over", flush=True)
            subprocess.run(["rm", "-rf", str(got)], check=True)
            attempt = 0
            continue
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
        kills += 1
        bad = partial_files(got) if got.exists() else []
        partial += bad
        print(f"{name}: kill {kills} at {delay:.1f} s of attempt {attempt}" + (f": PARTIAL {bad}" if bad else ""),
              flush=True)
        if kills == max(1, a.kills // 2) and got.exists():
            # Halfway: the interrupted run's folder turns read-only (a full share, a remount) for one resume.
            read_only = read_only_attempt(a.xtask, resume(got), work, name, a.threads, got)
            print(f"{name}: read-only resume: {read_only['outcome']}, exit {read_only['exit_code']}, "
                  f"{'unchanged' if read_only['unchanged'] else 'CHANGED'}", flush=True)
    # The disk fills up: every file is limited to half the reference's largest, so a checkpoint (or the
    # largest output) cannot be written; the run must stop with an error naming the failed write, leave no
    # partial file, and resume once there is room.
    largest = max(p.stat().st_size for p in ref.rglob("*") if p.is_file())
    full = disk_full(a.xtask, resume(got) if got.exists() else fresh(got), work, name, a.threads, largest // 2, got)
    full["partial_files"] = partial_files(got) if got.exists() else []
    partial += full["partial_files"]
    print(f"{name}: disk full: exit {full['exit_code']}, {full['last_lines'][-1:]}", flush=True)
    args = resume(got) if got.exists() else fresh(got)
    run_to_end(a.xtask, args, log, a.threads)
    diffs = compare(ref, got)
    report[name] = {
        "kills": kills,
        "attempts_finished_before_their_kill": finished_early,
        "partial_files": partial,
        "differences": diffs,
        "reference_wall_s": round(ref_s, 1),
        "soak_wall_s": round(time.monotonic() - t0, 1),
    }
    report[name]["disk_full"] = full
    report[name]["read_only"] = read_only
    ro_ok = read_only is None or (
        read_only["unchanged"] and not read_only["panicked"] and read_only["outcome"] != "UNCLEAR ERROR")
    ok = not diffs and not partial and full["error_names_the_failed_write"] and ro_ok
    print(f"{name}: {kills} kills, final state {'identical to' if ok else 'DIFFERS from'} the reference"
          + ("" if ok else f": {diffs + partial}"), flush=True)
    return not ok


if __name__ == "__main__":
    main()
