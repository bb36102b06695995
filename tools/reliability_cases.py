"""The reliability cases of issue 24, run as a user meets them: per case the command, its exit
code, whether a traceback was printed, and the first stderr line; a table at the end.

    python tools/reliability_cases.py      (as root for the tmpfs full-disk cases)

Works in /tmp/rel_m (removed first). The tests in tests/reliability, tests/cli and
tests/distributed/test_signals.py assert the same behaviours in the default suite.
"""

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py

REPO = Path(__file__).resolve().parents[1]
PY = str(REPO / ".venv/bin/python")
TR = str(REPO / ".venv/bin/torchrun")
W = Path("/tmp/rel_m")
shutil.rmtree(W, ignore_errors=True)
W.mkdir()
ENV = dict(os.environ, OMP_NUM_THREADS="1", TORCHSPH_NO_PROGRESS="1")
T = ["runtime.threads=1", "output.progress=false"]
HS = ["scene=hydrostatic", "scene.dx=0.05", "scene.H=0.3", "scene.W=0.3", *T]
rows = []


def run(label, args, *, launcher=None, timeout=600, expect=None):
    cmd = [*(launcher or [PY, "-m"]), "torchsph", *args] if args is not None else launcher
    t0 = time.time()
    r = subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=timeout, cwd=W)
    err = [ln for ln in r.stderr.splitlines() if ln.strip()]
    tb = "Traceback" in r.stderr
    head = next(
        (ln for ln in err if not ln.startswith("torchsph: warning")), err[-1] if err else ""
    )
    ok = (expect is None or r.returncode in expect) and not tb
    rows.append((label, r.returncode, ok, f"{time.time() - t0:.0f}s", head[:240]))
    print(rows[-1], flush=True)
    return r


def h5_ok(p):
    try:
        with h5py.File(p, "r") as f:
            return len(f["frames"])
    except Exception as e:  # noqa: BLE001
        return f"unreadable {e}"


# 1 full disk (the command on a 2 MB tmpfs) and a 4 kB one
for size in ("2M", "4k"):
    d = W / f"disk{size}"
    d.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(d)], check=True)
    try:
        run(
            f"1 full disk {size}",
            ["scene.t_end=0.1", *T, f"hydra.run.dir={d}/run", "output.every=0.001"],
            expect={3},
        )
        tmp = list(d.rglob("*.tmp"))
        print(
            "  tmp files",
            tmp,
            "h5",
            h5_ok(d / "run/dam_break.h5") if (d / "run/dam_break.h5").exists() else None,
        )
    finally:
        subprocess.run(["umount", str(d)])

# 2 restart checks
run("2 hydrostatic ck", [*HS, "output.max_steps=5", f"hydra.run.dir={W}/hs"], expect={0})
ck = W / "hs/checkpoint.pt"
run(
    "2a scene=dam_break",
    [*T, "scene=dam_break", f"restart={ck}", f"hydra.run.dir={W}/x2a"],
    expect={2},
)
shutil.copy(ck, W / "hs/checkpoint.failed.rank1.pt")
run(
    "2b rank part",
    [*T, f"restart={W}/hs/checkpoint.failed.rank1.pt", f"hydra.run.dir={W}/x2b"],
    expect={2},
)
run(
    "2c dx 0.03 ck",
    [*T, "scene.dx=0.03", "output.max_steps=3", f"hydra.run.dir={W}/d03"],
    expect={0},
)
run(
    "2c scene.dx=0.02",
    [*T, "scene.dx=0.02", f"restart={W}/d03/checkpoint.pt", f"hydra.run.dir={W}/x2c"],
    expect={2},
)
run(
    "2d tg ck",
    ["scene=taylor_green", "scene.dx=0.1", *T, "output.max_steps=3", f"hydra.run.dir={W}/tg"],
    expect={0},
)
r = run(
    "2d tg restart w/o scene",
    [*T, "output.max_steps=3", f"restart={W}/tg/checkpoint.pt"],
    expect={0},
)
print("  out:", r.stdout.splitlines()[-1])

# 3 a finished folder
before = sorted((p, p.stat().st_mtime_ns) for p in (W / "hs").rglob("*"))
run("3 into a finished folder", [*HS, "output.max_steps=2", f"hydra.run.dir={W}/hs"], expect={2})
print(
    "  folder unchanged:",
    before == sorted((p, p.stat().st_mtime_ns) for p in (W / "hs").rglob("*")),
)

# 4 size
run("4 scene.dx=1e-5", ["scene.dx=1e-5", *T], expect={2})

# 5 validation
run(
    "5a output.fields=[]",
    [*HS, "output.fields=[]", "output.max_steps=2", f"hydra.run.dir={W}/x5a"],
    expect={2},
)
run(
    "5b mirror+corrected",
    [
        "scheme=isph",
        "scheme.walls=mirror",
        "scheme.operators=corrected",
        *T,
        f"hydra.run.dir={W}/x5b",
    ],
    expect={2},
)
run("5c scene.foo=1", ["scene.foo=1", *T], expect={2})
run("5d scheme=ispx", ["scheme=ispx", *T], expect={2})

# 6 two SIGTERMs 20 ms apart
d6 = W / "sig"
p = subprocess.Popen(
    [
        PY,
        "-m",
        "torchsph",
        *HS,
        "scene.dx=0.004",
        "scene.t_end=10",
        "output.every=0",
        "output.checkpoint_every=0",
        f"hydra.run.dir={d6}",
    ],
    stdout=subprocess.PIPE,
    stderr=subprocess.PIPE,
    env=ENV,
    cwd=W,
)
while not (d6 / "hydrostatic.h5").exists():
    time.sleep(0.05)
time.sleep(1)
p.send_signal(signal.SIGTERM)
time.sleep(0.02)
p.send_signal(signal.SIGTERM)
_, e = p.communicate()
rows.append(
    (
        "6 two SIGTERMs",
        p.returncode,
        p.returncode == 130
        and (d6 / "checkpoint.interrupted.pt").exists()
        and b"Traceback" not in e,
        "",
        e.decode().strip().splitlines()[-1][:240],
    )
)
print(rows[-1])
r = run(
    "6 restart it",
    [*T, f"restart={d6}/checkpoint.interrupted.pt", "output.max_steps=3"],
    expect={0},
)

# 6' kill -9: the file readable, the last checkpoint loads
d9 = W / "k9"
p = subprocess.Popen(
    [
        PY,
        "-m",
        "torchsph",
        *HS,
        "scene.dx=0.01",
        "scene.t_end=10",
        "output.every=0.002",
        "output.checkpoint_every=0.004",
        f"hydra.run.dir={d9}",
    ],
    stdout=subprocess.PIPE,
    stderr=subprocess.PIPE,
    env=ENV,
    cwd=W,
)
while not (d9 / "checkpoint.pt").exists():
    time.sleep(0.05)
time.sleep(1)
p.kill()
p.communicate()
sys.path.insert(0, str(REPO))
from torchsph.io.checkpoint import load_checkpoint  # noqa: E402

print(
    "  kill -9: h5 frames",
    h5_ok(d9 / "hydrostatic.h5"),
    "ck step",
    load_checkpoint(d9 / "checkpoint.pt")["step"],
)
run(
    "6' restart after kill -9",
    [*T, f"restart={d9}/checkpoint.pt", "output.max_steps=3"],
    expect={0},
)

# 7 fixed dt far above the limit
run("7 scheme.dt=0.01", ["scheme=wcsph", "scheme.dt=0.01", *T, f"hydra.run.dir={W}/x7"], expect={3})
run(
    "7 + retry",
    ["scheme=wcsph", "scheme.dt=0.01", "runtime.on_failure=retry", *T, f"hydra.run.dir={W}/x7r"],
    expect={3},
)

# 8 solver failure
S8 = [
    "scheme=isph",
    "solver.preconditioner=jacobi",
    "solver.raise_on_fail=true",
    "solver.maxiter=2",
    "solver.fallback=none",
    *T,
]
run("8 solver failure", [*S8, f"hydra.run.dir={W}/x8"], expect={3})
run("8 + retry", [*S8, "runtime.on_failure=retry", f"hydra.run.dir={W}/x8r"], expect={3})

# 9 validate on bad files
(W / "random.h5").write_bytes(os.urandom(4096))
good = W / "hs/hydrostatic.h5"
(W / "trunc.h5").write_bytes(good.read_bytes()[:3000])
(W / "empty.h5").write_bytes(b"")
for name in ("random.h5", "trunc.h5", "empty.h5", "missing.h5"):
    run(
        f"9 validate lobovsky {name}",
        None,
        launcher=[PY, "-m", "torchsph.validate", "lobovsky", str(W / name)],
        expect={2},
    )

# 10 read-only folder, a file as run folder
ro = W / "ro"
ro.mkdir()
os.chmod(ro, 0o555)
ENV_RO = dict(ENV)
r10 = subprocess.run(
    [
        "setpriv",
        "--reuid=65534",
        "--regid=65534",
        "--clear-groups",
        PY,
        "-m",
        "torchsph",
        *HS,
        f"hydra.run.dir={ro}/run",
    ],
    capture_output=True,
    text=True,
    env=ENV_RO,
    cwd="/tmp",
)
rows.append(
    (
        "10 read-only folder (as nobody)",
        r10.returncode,
        r10.returncode == 2 and "Traceback" not in r10.stderr,
        "",
        r10.stderr.strip()[:240],
    )
)
print(rows[-1])
(W / "afile").write_text("x")
run("10 run dir is a file", [*HS, f"hydra.run.dir={W}/afile"], expect={2})

# 11 sweep: the failing first job does not stop the second
r = run(
    "11 sweep",
    [
        "-m",
        "scene.dx=0.03",
        "scene.t_end=0.06",
        "neighbours.spray_speed=0",
        "scheme.dt=0.01,null",
        *T,
        f"hydra.sweep.dir={W}/sw",
    ],
    expect={1},
)
print("  outputs:", sum(ln.startswith("output: ") for ln in r.stdout.splitlines()))

# 12 torchrun SIGTERM
d12 = W / "tr"
p = subprocess.Popen(
    [
        TR,
        "--nproc_per_node=2",
        "--master_port=29677",
        "-m",
        "torchsph",
        "scene.dx=0.05",
        *T,
        "scene.t_end=20",
        "output.every=0.01",
        f"hydra.run.dir={d12}",
    ],
    stdout=subprocess.PIPE,
    stderr=subprocess.PIPE,
    env=ENV,
    cwd=W,
)
while not (d12 / "dam_break.h5").exists():
    time.sleep(0.05)
time.sleep(1)
p.send_signal(signal.SIGTERM)
_, e = p.communicate()
e = e.decode()
ck12 = d12 / "checkpoint.interrupted.pt"
rows.append(
    (
        "12 torchrun SIGTERM",
        p.returncode,
        ck12.exists(),
        "",
        [ln for ln in e.splitlines() if "interrupted" in ln][:1],
    )
)
print(rows[-1])
run("12 restart on 1 rank", [*T, f"restart={ck12}", "scene.t_end=0.1"], expect={0})
print("  stale interrupted gone:", not ck12.exists())

# 13 diverging run
run(
    "13 tg isph second_order",
    [
        "scene=taylor_green",
        "scheme=isph",
        "scheme.operators=second_order",
        "scene.dx=0.04",
        "scene.t_end=0.5",
        "runtime.threads=2",
        "output.progress=false",
        f"hydra.run.dir={W}/x13",
    ],
    expect={3},
    timeout=900,
)

# 14 stable key
run(
    "14 tg scene.nu=0.01",
    ["scene=taylor_green", "scene.nu=0.01", *T, "output.max_steps=3", f"hydra.run.dir={W}/x14"],
    expect={0},
)

# smaller
run(
    "s restart past t_end",
    [*T, f"restart={W}/hs/checkpoint.pt", "scene.t_end=0.0001", f"hydra.run.dir={W}/xs1"],
    expect={2},
)
run("s scene.disorder=0.7", [*HS, "scene.disorder=0.7", f"hydra.run.dir={W}/xs2"], expect={2})
run("s scene.dx=nan", [*HS, "scene.dx=nan", f"hydra.run.dir={W}/xs3"], expect={2})

print("\nSUMMARY")
for row in rows:
    print(row)
print(sum(1 for r in rows if r[2]), "of", len(rows), "handled cleanly")
