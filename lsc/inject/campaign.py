"""A fault-injection campaign: plan, run (local pool or Ray), record (docs/faults.md).

``prepare`` checks every input before any work and yields the fault list; ``run`` executes
the faults the database lacks, in id order, batch by batch, writing each batch as it
returns. Results do not depend on the executor or the worker count: every fault is a pure
function of the binary, its frame and the settings (``Config``).
"""

from __future__ import annotations

import hashlib
import socket
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterator, Sequence

from lsc.errors import LscInputError
from lsc.ir.extras import require
from lsc.ir.progress import Progress, as_progress
from lsc.inject import db as campaign_db
from lsc.inject.engine import DEFAULT_SNAPSHOTS, Engine, Result
from lsc.inject.faults import (Fault, FaultModel, Universe, build_strata, campaign_key, plan)
from lsc.inject.outcome import Outcome, Thresholds
from lsc.inject.stats import check_fraction, sample_size

BATCH = 16                      # faults per task sent to a worker
DEFAULT_FRAMES = 2
DEFAULT_MARGIN = 0.05
MITIGATION_CALIB_FRAMES = 4     # calibration scenes the mitigations' bounds come from


@dataclass(frozen=True)
class Config:
    """What a campaign's results depend on (stored in its database; --resume must match)."""

    frames: int = DEFAULT_FRAMES
    seed: int = 0
    strata: tuple[str, ...] = ("storage",)
    fault_model: FaultModel = FaultModel.SEU
    storages: tuple[str, ...] = ()
    n: int | None = None
    margin: float = DEFAULT_MARGIN
    confidence: float = 0.95
    thresholds: Thresholds = field(default_factory=Thresholds)
    snapshots: int = DEFAULT_SNAPSHOTS
    mitigations: tuple[str, ...] = ()
    tmr_ranking: tuple[str, ...] = ()            # tmr's layer ranking, resolved by ``prepare``
    tmr_source: str = ""                         # "campaign" | "criticality" (``--tmr-ranking``)

    def checked(self) -> "Config":
        if self.frames < 1:
            raise LscInputError(f"--frames must be at least 1, got {self.frames}")
        if self.n is not None and self.n < 1:
            raise LscInputError(f"-n must be at least 1, got {self.n}")
        if self.snapshots < 1:
            raise LscInputError(f"--snapshots must be at least 1, got {self.snapshots}")
        check_fraction(self.margin, "--margin")
        check_fraction(self.confidence, "--confidence")
        self.thresholds.checked()
        return self

    def to_json(self) -> dict:
        d = asdict(self)
        d["fault_model"] = self.fault_model.value
        d["strata"], d["storages"], d["mitigations"] = list(self.strata), list(self.storages), list(self.mitigations)
        d["tmr_ranking"] = list(self.tmr_ranking)
        return d

    def sizes(self) -> Callable[[int], int]:
        if self.n is not None:
            return lambda pop: min(pop, self.n)
        return lambda pop: sample_size(pop, self.margin, self.confidence)

    def runner(self, target, out_dir: Path, frames):
        """The mitigated execution (``lsc.inject.mitigations``) or None."""
        if not self.mitigations:
            return None
        from lsc.inject import mitigations

        tmr = "tmr" in self.mitigations
        return Mitigated(mitigations, mitigations.plan(
            self.mitigations, target, out_dir, calibration_frames(target),
            tmr_ranking=self.tmr_ranking if tmr else None, tmr_source=self.tmr_source or "campaign"))


class Mitigated:
    """Runs a frame with a mitigation plan in place; ``screen`` decides first what the
    storage-level mechanisms do with an upset."""

    def __init__(self, module, plan):
        self.m, self.plan = module, plan

    def __call__(self, target, feeds, flips, **kw):
        return self.m.run_mitigated(target, self.plan, feeds, flips, **kw)

    @property
    def plain(self) -> bool:
        """Whether a run that passed ``screen`` is the plain one (no clamp, no TMR acts in it:
        SECDED and the CRC act on storage only)."""
        return not self.plan.clamps and not self.plan.tmr

    def boundaries(self, steps) -> list[int]:
        """The steps of ``steps`` a mitigated run has a state at (none inside a TMR layer)."""
        return [s for s in steps if not any(la.first_step < s < la.first_step + la.n_steps for la in self.plan.tmr)]

    def screen(self, flips) -> tuple[Outcome, str] | None:
        d = self.m.screen(self.plan, flips)
        if d is self.m.Decision.CORRECTED:
            return Outcome.MASKED, "corrected by a mitigation"
        if d is self.m.Decision.DETECTED:
            return Outcome.DUE, "detected by a mitigation"
        return None


def calibration_frames(target) -> list[dict]:
    """The compile's default calibration scenes (seed 0), not the campaign's held-out frames."""
    from lsc.data.lunar import LunarSource

    spec = target.inputs[0]
    src = LunarSource(MITIGATION_CALIB_FRAMES, size=tuple(spec.shape[2:4]), seed=0, input_name=spec.name)
    return list(src.feeds(MITIGATION_CALIB_FRAMES))


# ---------------------------------------------------------------------- the binary
def _artifact(out_dir: Path):
    from lsc.compiler.run import resolve_artifact

    if not Path(out_dir).is_dir():
        raise LscInputError(f"{out_dir} is not a compile output directory")
    return resolve_artifact(Path(out_dir), None)


def open_target(out_dir: Path, config: Config):
    """(fault target, universe, frames) of ``out_dir``."""
    from lsc.compiler import report as report_io
    from lsc.data.feeds import load_inputs

    backend, path = _artifact(out_dir)
    target = backend.fault_target(path)
    section = (report_io.load(out_dir).get("backends") or {}).get(backend.name) \
        if (Path(out_dir) / "report.json").is_file() else None
    smap = backend.storage_map(path, section)
    if smap is None:
        raise LscInputError(f"backend {backend.name!r} has no storage model to time the faults with")
    frames = load_inputs(None, target.inputs, n=config.frames)
    return target, Universe(target, smap, config.fault_model), frames


def sha256_of(out_dir: Path) -> str:
    _, path = _artifact(out_dir)
    return hashlib.sha256(path.read_bytes()).hexdigest()


@dataclass
class Plan:
    """A prepared campaign: its settings, strata, faults and the database holding them."""

    out_dir: Path
    db: Path
    config: Config
    sha256: str
    faults: list[Fault]
    todo: list[Fault]
    strata: list
    meta: dict
    storage_rows: list[tuple]

    @property
    def n_strata(self) -> int:
        return len(self.strata)


def _storages(u: Universe, config: Config) -> tuple[str, ...]:
    known = tuple(u.storages)
    bad = [s for s in config.storages if s not in known]
    if bad:
        raise LscInputError(f"unknown storage {bad[0]!r} in --storages (known: {', '.join(known)})")
    return config.storages or known


def prepare(out_dir: Path, db_path: Path, config: Config, resume: bool) -> Plan:
    """Check everything, plan the fault list and create or reopen the database."""
    config = config.checked()
    sha = sha256_of(out_dir)
    config = _with_tmr_ranking(out_dir, config, sha, None)
    if db_path.exists() and not resume:
        raise LscInputError(f"{db_path} exists: pass --resume to continue it or choose another --db")
    if resume and db_path.exists():
        _check_resumable(db_path, sha, config)
    target, u, _ = open_target(out_dir, config)
    storages = _storages(u, config)
    strata, members = build_strata(u, config.strata, storages, config.sizes())
    faults = plan(u, strata, members, campaign_key(sha, config.frames, config.seed, config.strata,
                                                   config.fault_model, storages), config.frames)
    meta = {"sha256": sha, "artifact": _artifact(out_dir)[1].name, "config": config.to_json(),
            "frame_seconds": u.frame_seconds, "faults": len(faults)}
    rows = [(s, u.storages[s], u.live_exposure(s), u.total_exposure(s)) for s in storages]
    done: set[int] = set()
    if db_path.exists():
        con = campaign_db.connect(db_path)
        try:
            done = campaign_db.done_ids(con)
        finally:
            con.close()
    return Plan(Path(out_dir), db_path, config, sha, faults, [f for f in faults if f.id not in done], strata,
                meta, rows)


def _with_tmr_ranking(out_dir: Path, config: Config, sha: str, source) -> Config:
    """``config`` with tmr's ranking resolved here, in the driver (workers, Ray's included, see
    only the artifact): from ``source`` (``--tmr-ranking``), else OUT_DIR/inject.db."""
    if "tmr" not in config.mitigations:
        if source is not None:
            raise LscInputError("--tmr-ranking needs --mitigations tmr")
        return config
    if config.tmr_source and source is None:
        return config
    from lsc.inject import mitigations

    ranking, where = mitigations.tmr_ranking(source, Path(out_dir), sha)
    return replace(config, tmr_ranking=ranking, tmr_source=where)


def resolve_tmr_ranking(out_dir: Path, config: Config, source: str | Path | None) -> Config:
    """``--tmr-ranking DB|criticality`` applied to ``config`` (a database of another binary or
    a mitigated one: LscInputError)."""
    return _with_tmr_ranking(out_dir, config, sha256_of(out_dir), source)


def _open_db(p: Plan):
    """The campaign database, created when the first results arrive (a campaign that fails to
    start leaves none)."""
    if not p.db.exists():
        campaign_db.create(p.db, p.meta, p.strata, p.storage_rows)
    return campaign_db.connect(p.db)


def _check_resumable(db_path: Path, sha: str, config: Config) -> None:
    con = campaign_db.connect(db_path)
    try:
        meta = campaign_db.meta(con)
    finally:
        con.close()
    if meta.get("sha256") != sha:
        raise LscInputError(f"{db_path} is a campaign of another binary (sha256 "
                            f"{str(meta.get('sha256'))[:12]}…, this one {sha[:12]}…)")
    old = meta.get("config") or {}
    defaults = Config().to_json()                # keys a database from before them lacks
    diff = sorted(k for k, v in config.to_json().items() if old.get(k, defaults.get(k)) != v)
    if diff:
        raise LscInputError(f"{db_path} holds a campaign with other settings ({', '.join(diff)} differ)")


# ---------------------------------------------------------------------- executors
_ENGINE: Engine | None = None


def _init_worker(out_dir: str, config: Config) -> None:
    global _ENGINE
    from lsc.inject.engine import load_engine

    _ENGINE = load_engine(Path(out_dir), config)


def _run_batch(batch: list[Fault]) -> list[Result]:
    return [_ENGINE.run(f) for f in batch]


def _batches(faults: Sequence[Fault]) -> list[list[Fault]]:
    return [list(faults[i:i + BATCH]) for i in range(0, len(faults), BATCH)]


def _local(p: Plan, workers: int) -> Iterator[list[Result]]:
    if workers <= 1:
        _init_worker(str(p.out_dir), p.config)
        for b in _batches(p.todo):
            yield _run_batch(b)
        return
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(workers, _init_worker, (str(p.out_dir), p.config)) as pool:
        yield from pool.imap_unordered(_run_batch, _batches(p.todo))


def check_address(address: str | None) -> None:
    """LscInputError unless ``address`` (``auto``, ``ray://HOST:PORT`` or ``HOST:PORT``) is
    well-formed and, for a host, accepts a TCP connection within 3 s."""
    if address is None or address == "auto":
        return
    hostport = address[len("ray://"):] if address.startswith("ray://") else address
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        raise LscInputError(f"--address {address!r} is not auto, ray://HOST:PORT or HOST:PORT")
    try:
        socket.create_connection((host, int(port)), timeout=3).close()
    except OSError as exc:
        raise LscInputError(f"cannot reach the Ray cluster at {address}: {exc.strerror or exc}") from None


def require_ray() -> None:
    require("ray", "ray", "--executor ray")


def _ray(p: Plan, workers: int, address: str | None) -> Iterator[list[Result]]:
    import ray
    from ray.util import ActorPool

    try:
        if address is None:
            ray.init(num_cpus=max(1, workers), include_dashboard=False, log_to_driver=False,
                     configure_logging=False)
        else:
            ray.init(address=address, log_to_driver=False, configure_logging=False)
    except (ConnectionError, ValueError, RuntimeError) as exc:
        raise LscInputError(f"cannot start Ray at {address or 'a local instance'}: "
                            f"{str(exc).splitlines()[0][:120]}") from None
    try:
        files = {name: (p.out_dir / name).read_bytes() for name in _shipped(p.out_dir)}
        worker = ray.remote(num_cpus=1)(_RayWorker)
        actors = [worker.remote(files, p.config) for _ in range(max(1, workers))]
        yield from ActorPool(actors).map_unordered(lambda a, b: a.run.remote(b), _batches(p.todo))
    finally:
        ray.shutdown()


def _shipped(out_dir: Path) -> list[str]:
    """The OUT_DIR files a remote worker rebuilds the target from."""
    backend, path = _artifact(out_dir)
    names = [path.name] + [n for n in ("report.json",) if (out_dir / n).is_file()]
    return names


class _RayWorker:
    """A Ray actor: the OUT_DIR files written into a private directory, one Engine."""

    def __init__(self, files: dict[str, bytes], config: Config):
        import tempfile

        from lsc.inject.engine import load_engine

        self.dir = Path(tempfile.mkdtemp(prefix="lsc-inject-"))
        for name, data in files.items():
            (self.dir / name).write_bytes(data)
        self.engine = load_engine(self.dir, config)

    def run(self, batch: list[Fault]) -> list[Result]:
        return [self.engine.run(f) for f in batch]


def run(p: Plan, workers: int = 1, executor: str = "local", address: str | None = None,
        progress: "Progress | bool" = False) -> int:
    """Run the faults ``p`` lacks; returns how many were written."""
    if workers < 1:
        raise LscInputError(f"--workers must be at least 1, got {workers}")
    if executor == "ray":
        require_ray()
        check_address(address)
        stream = _ray(p, workers, address)
    elif executor == "local":
        if address is not None:
            raise LscInputError("--address needs --executor ray")
        stream = _local(p, workers)
    else:
        raise LscInputError(f"unknown --executor {executor!r} (known: local, ray)")
    by_id = {f.id: f for f in p.todo}
    bar = as_progress(progress).bar(len(p.todo), desc="inject", unit="fault")
    con, written = None, 0
    try:
        for results in stream:
            con = con or _open_db(p)
            written += campaign_db.write(con, by_id, results)
            bar.update(len(results))
        con = con or _open_db(p)
    finally:
        bar.close()
        if con is not None:
            con.close()
    return written


