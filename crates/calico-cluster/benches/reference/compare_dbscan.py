#!/usr/bin/env python3
"""Side-by-side DBSCAN timings and exactness on the same points, eps and min_samples, in ONE run.

Compared: calico (`xtask cluster`, 1 and 2 threads), scikit-learn (`DBSCAN(n_jobs=-1)`), Open3D
(`PointCloud.cluster_dbscan`, 2-D as z = 0) and the `dbscan` PyPI package (Wang, Gu and Shun's parallel grid
DBSCAN; 1 and 2 threads via PARLAY_NUM_THREADS). Each library runs in its own subprocess (so thread settings
and memory are isolated; scikit-learn and Open3D get an address-space limit), repeats the clustering and
reports the median of the clustering calls alone (no file input/output, points already as float64).

Exactness: against scikit-learn, core points must be identical and labels identical up to renumbering
(calico with `--border sklearn`, which reproduces scikit-learn's border assignment) ; the default
nearest-core rule must agree on core points, noise and the partition of core points.

Usage, from the workspace root (requirements.txt pins numpy, scikit-learn, open3d-cpu and dbscan; the
environment is made on first use in target/py/ref-cluster):
  PY=$(bash scripts/ref-venv.sh ref-cluster crates/calico-cluster/benches/reference/requirements.txt)
  "$PY" crates/calico-cluster/benches/reference/compare_dbscan.py --xtask target/debug/xtask \
      --clouds /tmp/clouds --out results.json
The clouds are written by `cargo run -p calico-cluster --example write_cloud -- DIR`.
"""
import argparse
import json
import os
import resource
import subprocess
import sys
import time

CLOUDS = [("34k", "sweep_34k.bin"), ("340k", "sweeps_340k.bin")]
CONFIGS = [("3d", 3, 0.5, 5), ("2d", 2, 0.75, 5)]


def load(path, dims):
    import numpy as np

    pts = np.fromfile(path, dtype=np.float32).reshape(-1, 5)
    return np.ascontiguousarray(pts[:, :dims].astype(np.float64))


def worker(a):
    """Runs one library in this process and prints one JSON line."""
    import numpy as np

    X = load(a.points, a.dims)
    times, labels, core = [], None, None
    t_budget = time.perf_counter() + a.budget_s
    for _ in range(a.repeat):
        if a.lib == "sklearn":
            from sklearn.cluster import DBSCAN

            t0 = time.perf_counter()
            est = DBSCAN(eps=a.eps, min_samples=a.min_samples, n_jobs=-1).fit(X)
            times.append(time.perf_counter() - t0)
            labels = est.labels_
            core = np.zeros(len(X), dtype=bool)
            core[est.core_sample_indices_] = True
        elif a.lib == "open3d":
            import open3d as o3d

            X3 = X if a.dims == 3 else np.hstack([X, np.zeros((len(X), 1))])
            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(X3))
            t0 = time.perf_counter()
            labels = np.asarray(pcd.cluster_dbscan(eps=a.eps, min_points=a.min_samples, print_progress=False))
            times.append(time.perf_counter() - t0)
        elif a.lib == "pdbscan":
            from dbscan import DBSCAN

            t0 = time.perf_counter()
            labels, core = DBSCAN(X, eps=a.eps, min_samples=a.min_samples)
            times.append(time.perf_counter() - t0)
        if time.perf_counter() > t_budget:
            break
    np.asarray(labels, dtype=np.int32).tofile(a.labels_out)
    if core is not None:
        np.asarray(core, dtype=np.uint8).tofile(a.core_out)
    times_ms = sorted(t * 1e3 for t in times)
    print(json.dumps({"ms": times_ms[len(times_ms) // 2], "runs": len(times_ms), "all_ms": times_ms}))


def limit_memory(gb):
    def f():
        b = int(gb * 2**30)
        resource.setrlimit(resource.RLIMIT_AS, (b, b))

    return f


def run_json(cmd, env=None, preexec=None, timeout=300):
    t0 = time.time()
    try:
        p = subprocess.run(cmd, env=env, preexec_fn=preexec, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"error": f"timeout after {timeout} s"}
    if p.returncode != 0:
        tail = (p.stderr or p.stdout).strip().splitlines()[-1:] or [""]
        return {"error": f"exit {p.returncode} after {time.time() - t0:.0f} s: {tail[0][:200]}"}
    return json.loads(p.stdout.strip().splitlines()[-1])


def canonical(labels):
    import numpy as np

    out = np.full(len(labels), -1, dtype=np.int64)
    seen = {}
    for i, l in enumerate(labels.tolist()):
        if l >= 0:
            out[i] = seen.setdefault(l, len(seen))
    return out


def same_partition(a, b, mask):
    """Whether labelings a and b induce the same partition of the points in mask (noise must match too)."""
    import numpy as np

    a, b = a[mask], b[mask]
    if not np.array_equal(a < 0, b < 0):
        return False
    return np.array_equal(canonical(a), canonical(b))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--worker", action="store_true")
    ap.add_argument("--lib")
    ap.add_argument("--points")
    ap.add_argument("--dims", type=int)
    ap.add_argument("--eps", type=float)
    ap.add_argument("--min-samples", type=int)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--budget-s", type=float, default=30.0)
    ap.add_argument("--labels-out")
    ap.add_argument("--core-out")
    ap.add_argument("--xtask", default="target/debug/xtask")
    ap.add_argument("--clouds", default="/tmp/clouds")
    ap.add_argument("--work", default="/tmp/calico_compare")
    ap.add_argument("--out", default="compare_dbscan.json")
    ap.add_argument("--mem-gb", type=float, default=8.0)
    ap.add_argument("--sizes", default="34k,340k")
    a = ap.parse_args()
    if a.worker:
        return worker(a)

    import numpy as np

    os.makedirs(a.work, exist_ok=True)
    results = []
    for size, fname in CLOUDS:
        if size not in a.sizes.split(","):
            continue
        path = os.path.join(a.clouds, fname)
        for cname, dims, eps, ms in CONFIGS:
            row = {"cloud": size, "config": cname, "eps": eps, "min_samples": ms, "load_before": os.getloadavg()}
            lab = lambda tag: os.path.join(a.work, f"{size}_{cname}_{tag}.i32")
            core = lambda tag: os.path.join(a.work, f"{size}_{cname}_{tag}.u8")
            for t in (1, 2):
                for border in ("nearest-core", "sklearn"):
                    tag = f"calico_{t}t_{border}"
                    cmd = [a.xtask, "cluster", "--points", path, "--stride", "5", "--dims", str(dims), "--eps",
                           str(eps), "--min-samples", str(ms), "--threads", str(t), "--repeat", str(a.repeat),
                           "--border", border, "--out", lab(tag), "--core-out", core(tag)]
                    r = run_json(cmd)
                    if "dbscan_ms" in r:
                        r["ms"] = r.pop("dbscan_ms")
                    row[tag] = r
            base = [sys.executable, os.path.abspath(__file__), "--worker", "--points", path, "--dims", str(dims),
                    "--eps", str(eps), "--min-samples", str(ms), "--repeat", str(a.repeat),
                    "--budget-s", str(a.budget_s)]
            mem = limit_memory(a.mem_gb)
            for tag, lib, env in [("sklearn", "sklearn", {}), ("open3d", "open3d", {}),
                                  ("pdbscan_1t", "pdbscan", {"PARLAY_NUM_THREADS": "1"}),
                                  ("pdbscan_2t", "pdbscan", {"PARLAY_NUM_THREADS": "2"})]:
                for stale in (lab(tag), core(tag)):
                    if os.path.exists(stale):
                        os.remove(stale)
                cmd = base + ["--lib", lib, "--labels-out", lab(tag), "--core-out", core(tag)]
                pre = mem if lib in ("sklearn", "open3d") else None
                row[tag] = run_json(cmd, env={**os.environ, **env}, preexec=pre)
            row["load_after"] = os.getloadavg()
            check_exactness(row, lab, core)
            results.append(row)
            print_row(row)
    with open(a.out, "w") as f:
        json.dump(results, f, indent=1)
    print_table(results)


def check_exactness(row, lab, core):
    import numpy as np

    ref = "sklearn"
    if "error" in row["sklearn"]:
        # Fall back to the dbscan package as the reference for core points, noise and the core partition.
        ref = "pdbscan_1t"
        if "error" in row[ref]:
            row["exact"] = "no reference: " + row["sklearn"]["error"]
            return
    row["reference"] = ref
    sk_l = np.fromfile(lab(ref), dtype=np.int32)
    sk_c = np.fromfile(core(ref), dtype=np.uint8).astype(bool)
    row[ref]["clusters"] = int(sk_l.max() + 1)
    row[ref]["noise"] = int((sk_l < 0).sum())
    checks = {}
    for tag in ("calico_1t_sklearn", "calico_2t_sklearn", "calico_1t_nearest-core", "calico_2t_nearest-core",
                "pdbscan_1t", "pdbscan_2t", "open3d"):
        if "error" in row[tag]:
            checks[tag] = "error"
            continue
        l = np.fromfile(lab(tag), dtype=np.int32)
        c = np.fromfile(core(tag), dtype=np.uint8).astype(bool) if os.path.exists(core(tag)) else None
        res = {"core_identical": None if c is None else bool(np.array_equal(c, sk_c))}
        if tag == ref:
            continue
        if tag.endswith("_sklearn") and ref == "sklearn":
            res["labels_identical"] = bool(np.array_equal(l, sk_l))
        res["all_points_same_partition"] = bool(same_partition(l, sk_l, np.ones(len(l), dtype=bool)))
        res["core_points_same_partition"] = bool(same_partition(l, sk_l, sk_c))
        res["noise_identical"] = bool(np.array_equal(l < 0, sk_l < 0))
        row[tag]["clusters"] = int(l.max() + 1)
        row[tag]["noise"] = int((l < 0).sum())
        checks[tag] = res
    row["exact"] = checks


def fmt(r):
    return f"{r['ms']:.1f}" if "ms" in r else "failed"


def print_row(row):
    keys = ["calico_1t_nearest-core", "calico_2t_nearest-core", "sklearn", "open3d", "pdbscan_1t", "pdbscan_2t"]
    print(row["cloud"], row["config"], {k: fmt(row[k]) for k in keys}, "load", row["load_before"], file=sys.stderr)


def print_table(results):
    print("| cloud | dims, eps, min | calico 1T | calico 2T | scikit-learn (n_jobs=-1) | Open3D | dbscan pkg 1T | "
          "dbscan pkg 2T | clusters / noise (sklearn) | calico = sklearn | load 1-min before/after |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in results:
        ex = r["exact"]
        if isinstance(ex, dict):
            ref = r["reference"]
            okn = all(isinstance(ex.get(t), dict) and ex[t]["core_identical"] and ex[t]["core_points_same_partition"]
                      and ex[t]["noise_identical"] for t in ("calico_1t_nearest-core", "calico_2t_nearest-core"))
            if ref == "sklearn":
                ok = all(isinstance(ex.get(t), dict) and ex[t]["core_identical"] and ex[t]["labels_identical"]
                         for t in ("calico_1t_sklearn", "calico_2t_sklearn"))
                exact = f"{'yes' if ok else 'NO'} (sklearn-border labels), {'yes' if okn else 'NO'} (nearest-core)"
            else:
                exact = (f"scikit-learn failed; vs the dbscan package: {'yes' if okn else 'NO'} "
                         "(core points, noise, core partition)")
            cn = f"{r[ref]['clusters']} / {r[ref]['noise']}" + ("" if ref == "sklearn" else " (dbscan pkg)")
        else:
            exact, cn = ex, "-"
        print(f"| {r['cloud']} | {r['config']}, {r['eps']}, {r['min_samples']} | {fmt(r['calico_1t_nearest-core'])} | "
              f"{fmt(r['calico_2t_nearest-core'])} | {fmt(r['sklearn'])} | {fmt(r['open3d'])} | "
              f"{fmt(r['pdbscan_1t'])} | {fmt(r['pdbscan_2t'])} | {cn} | {exact} | "
              f"{r['load_before'][0]:.2f} / {r['load_after'][0]:.2f} |")


if __name__ == "__main__":
    main()
