"""The prediction store: the files of an evaluation folder, the checks that keep a folder
to one model and one dataset, and the resumable, shardable loop that fills it.

Shared by ``nemopose evaluate`` (:mod:`nemopose.eval.evaluation`) and ``nemopose baseline
evaluate`` (:mod:`nemopose.baseline.evaluate`); ``infer`` and ``detect`` keep their
settings files (:func:`check_settings_file`) and line files (:func:`read_predictions`,
:func:`append_rows`) with it too. Layout of an evaluation folder (several categories may
share one; each category is evaluated by its own call)::

    <out>/predictions/<category>/settings.json          what made the predictions (model, checkpoint, settings)
    <out>/predictions/<category>/data.json              per split: the records file they were made from
    <out>/predictions/<category>/<split>.<mode>.jsonl   one JSON line per image, in dataset order
    <out>/predictions/<category>/<split>.<mode>.rank<r>.jsonl   rank r's lines while a run is unfinished
    <out>/metrics.json, <out>/table.md                  the reports (:mod:`nemopose.eval.reports`)

Resumable: rows are appended per finished batch (flush + fsync), and a rerun skips every
image whose id is already in the split's prediction or shard files, provided the split's
records are the ones the folder's predictions were made from (``data.json``) and the
settings are the same (``settings.json``); otherwise the run is refused (use another
``--out``). Sharded (:class:`Shard`): image ``i`` of a split goes to rank
``i % world_size``; each rank appends to its own shard file, and rank 0 merges the shards
(in dataset order, atomically) once all ranks are done.
"""

from __future__ import annotations

import json
import logging
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, NamedTuple, Sequence

from ..data.format import PreparedFormatError, atomic_write_text, open_for_append
from ..settings import first_difference, name_problem

__all__ = [
    "EvalError",
    "PredictionFile",
    "PredictionFolder",
    "PredictionLoop",
    "Shard",
    "Counts",
    "prediction_files",
    "read_predictions",
    "append_rows",
    "merge_shards",
    "check_settings_file",
    "lock_out_dir",
    "open_splits",
    "shard_indices",
]

log = logging.getLogger(__name__)


class EvalError(ValueError):
    """Evaluation inputs or outputs are inconsistent; the message names the file or field."""


# -- line files -------------------------------------------------------------------------------


def read_predictions(path, key: str = "id") -> list[dict]:
    """The JSON lines of a prediction file ([] when it does not exist); every line must
    hold the field ``key`` (``id`` for dataset predictions, ``file`` for ``infer``'s).

    A torn last line (a run killed while writing) is ignored; any other malformed line
    raises :class:`EvalError` naming the file and the line.
    """
    path = Path(path)
    if not path.is_file():
        return []
    lines = path.read_bytes().split(b"\n")
    rows = []
    for number, raw in enumerate(lines, start=1):
        try:
            text = raw.decode("utf-8")
            if not text.strip():
                continue
            row = json.loads(text)
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            if number == len(lines):  # the last line has no newline: torn write
                log.warning("%s: ignoring a torn last line", path)
                continue
            what = "UTF-8 text" if isinstance(err, UnicodeDecodeError) else "valid JSON"
            raise EvalError(f"{path}: line {number} is not {what} ({getattr(err, 'msg', None) or err.reason})") from err
        if not isinstance(row, dict) or key not in row:
            raise EvalError(f"{path}: line {number} is not a prediction (field {key!r} missing)")
        rows.append(row)
    return rows


def append_rows(path: Path, rows: Sequence[dict]) -> None:
    """Append prediction lines durably (flush + fsync: a killed run keeps what it wrote).
    An OSError that names no file (a full disk: the write's, flush's or fsync's) is raised
    again naming ``path``; the rows on file before stay readable (a torn last line is cut
    by the next append)."""
    try:
        with open_for_append(path) as f:
            for row in rows:
                f.write(json.dumps(row, sort_keys=True) + "\n")
            f.flush()
            os.fsync(f.fileno())
    except OSError as err:
        if err.filename is not None or err.errno is None:
            raise
        raise OSError(err.errno, err.strerror or str(err), str(path)) from err


def read_json_object(path: Path, what: str) -> dict:
    """The JSON object in ``path``; EvalError naming the file when it is not one (``what``:
    what the object holds, for the message)."""
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise EvalError(f"{path}: not valid JSON ({getattr(err, 'msg', None) or err})") from err
    if not isinstance(value, dict):
        raise EvalError(f"{path}: expected a JSON object of {what}; got {type(value).__name__}")
    return value


def check_settings_file(
    path: Path, settings: dict, cosmetic: Sequence[str] = ("model", "checkpoint"), in_use: bool = True
) -> None:
    """Refuse ``settings`` that differ from those in the settings file ``path`` in any field
    but the ``cosmetic`` ones (a field there and not here, or here and not there, counts
    as a change), and write them when the file is missing or a cosmetic field changed.
    ``in_use``: whether results made with the file's settings exist (otherwise it is
    simply replaced)."""
    path, settings = Path(path), json.loads(json.dumps(settings))  # compared as read back
    if path.is_file() and in_use:
        old = read_json_object(path, "settings")
        kind = lambda d: d.get("method", "render-and-compare (NeMo)" if "mesh_type" in d else None)  # noqa: E731
        if None not in (kind(old), kind(settings)) and kind(old) != kind(settings):
            raise EvalError(
                f"{path}: this folder holds predictions of another kind of model ({kind(old)}, not {kind(settings)}); "
                "use another --out"
            )
        changed = first_difference(
            {k: v for k, v in old.items() if k not in cosmetic},
            {k: v for k, v in settings.items() if k not in cosmetic},
        )
        if changed:
            name, there, now = changed
            raise EvalError(
                f"{path}: the predictions in this folder were made with other settings "
                f"(field {name!r}: {there!r} there, {now!r} now); use another --out"
            )
        if all(old.get(k) == settings.get(k) for k in cosmetic):
            return
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(settings, indent=2, sort_keys=True) + "\n")


# -- an evaluation folder ---------------------------------------------------------------------


@dataclass(frozen=True)
class PredictionFile:
    """What a prediction file's name says: ``<split>.<mode>.jsonl`` (merged) or
    ``<split>.<mode>.rank<r>.jsonl`` (rank ``r``'s shard, while a run is unfinished)."""

    path: Path
    split: str
    mode: str
    rank: int | None  # None: the merged file


def prediction_files(folder) -> list[PredictionFile]:
    """The prediction files of a category folder, sorted by name (other files ignored)."""
    folder = Path(folder)
    found = []
    for path in sorted(folder.glob("*.jsonl")) if folder.is_dir() else []:
        # read from the right: a split's name may hold dots itself
        head, _, last = path.name[: -len(".jsonl")].rpartition(".")
        rank = None
        if re.fullmatch(r"rank[0-9]+", last, flags=re.ASCII) and "." in head:
            rank = int(last[4:])
            head, _, last = head.rpartition(".")
        if head and last:
            found.append(PredictionFile(path, head, last, rank))
    return found


# What may differ between the categories of one folder: their own checkpoints (and, for the
# specific baseline, crop layouts) and where each was evaluated; all else is one model's setting.
_PER_CATEGORY_SETTINGS = (
    "checkpoint",
    "checkpoint_step",
    "weights_sha256",
    "layout",
    "device",
    "pose.device",
    "pose.backend",
)


class PredictionFolder:
    """One category's predictions in an evaluation folder, ``<out>/predictions/<category>``
    (the module doc), and the checks that keep them to one model and one dataset."""

    def __init__(self, out_dir, category: str):
        if name_problem(category):  # it is a folder name: "../x" would write outside out_dir
            raise EvalError(f"category: {name_problem(category)}")
        self.out_dir = Path(out_dir)
        self.category = category
        self.path = self.out_dir / "predictions" / category

    def merged_file(self, split: str, mode: str) -> Path:
        return self.path / f"{split}.{mode}.jsonl"

    def shard_file(self, split: str, mode: str, rank: int) -> Path:
        return self.path / f"{split}.{mode}.rank{rank}.jsonl"

    def shard_files(self, split: str, mode: str) -> list[Path]:
        files = prediction_files(self.path)
        return [f.path for f in files if (f.split, f.mode) == (split, mode) and f.rank is not None]

    def holds_predictions(self, split: str | None = None) -> bool:
        """Whether the folder has a non-empty prediction file (merged or a shard), of
        ``split`` or of any split."""

        def non_empty(path: Path) -> bool:
            try:
                return path.stat().st_size > 0
            except FileNotFoundError:  # a shard merged away meanwhile: its rows are in the merged file
                return False

        return any(non_empty(f.path) for f in prediction_files(self.path) if split is None or f.split == split)

    def done_ids(self, split: str, mode: str) -> set[str]:
        """The ids that have a prediction of ``mode``, in the merged file or a shard."""
        done = {r["id"] for r in read_predictions(self.merged_file(split, mode))}
        for shard in self.shard_files(split, mode):
            done |= {r["id"] for r in read_predictions(shard)}
        return done

    def append(self, split: str, mode: str, rank: int, rows: Sequence[dict]) -> None:
        """Append rows to rank ``rank``'s shard file (durably: :func:`append_rows`)."""
        append_rows(self.shard_file(split, mode, rank), rows)

    def merge(self, split: str, mode: str, order: Sequence[str] | None = None) -> Path:
        """Fold the shard files of a split into its prediction file (atomically), in ``order``
        (dataset ids; others after them), one row per id; the shard files are removed."""
        merged = self.merged_file(split, mode)
        shards = self.shard_files(split, mode)
        rows: dict[str, dict] = {}
        for path in [merged] + shards:
            for row in read_predictions(path):
                rows.setdefault(row["id"], row)
        rank_of = {rid: n for n, rid in enumerate(order or [])}
        ordered = sorted(rows.values(), key=lambda r: (rank_of.get(r["id"], len(rank_of)), r["id"]))
        merged.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(merged, "".join(json.dumps(r, sort_keys=True) + "\n" for r in ordered))
        for path in shards:
            path.unlink(missing_ok=True)
        return merged

    def refuse_foreign_ids(self, split: str, mode: str, done: set, ids: Sequence[str], records_file) -> None:
        """EvalError when the split's predictions (ids ``done``) hold ids that its records
        (``ids``, from ``records_file``) do not have: they would be counted in its metrics."""
        foreign = sorted(set(done) - set(ids))
        if foreign:
            raise EvalError(
                f"{self.merged_file(split, mode)} (or its shards) holds predictions of ids that {records_file} does "
                f"not have (first: {foreign[0]!r}); remove those lines or use another --out"
            )

    def check_settings(self, settings: dict, *, in_use: bool | None = None) -> None:
        """Refuse to mix predictions made with different settings in one folder.

        Everything that changes a prediction must match the folder's ``settings.json``
        (:func:`check_settings_file`); the model name (cosmetic) and the checkpoint's file
        path may change, and are then updated. A folder without predictions yet (a run that
        failed before its first) takes the new settings, unless ``in_use`` says the settings
        on file hold anyway (None: whether the folder has predictions). The folder's other
        categories must share the settings too (:meth:`_check_other_categories`).
        """
        holds = self.holds_predictions()
        if holds and not (self.path / "settings.json").is_file():
            raise EvalError(
                f"{self.path} holds predictions but no settings.json, so what made them is unknown; use another --out, "
                "or delete the predictions to make them again"
            )
        self._check_other_categories(settings)  # first: a refusal must leave nothing written
        check_settings_file(self.path / "settings.json", settings, in_use=holds if in_use is None else in_use)

    def _check_other_categories(self, settings: dict) -> None:
        """Refuse settings that differ from those of the folder's other categories (a solver
        setting, the mesh type, ...): the tables average every category of a model into one
        row, which must not mix, e.g., an ablation into the main results. Another model name
        only warns (it gives the category a row of its own), so that a folder can be renamed
        one category at a time."""

        def comparable(values: dict) -> dict:
            values = json.loads(json.dumps(values))
            for name in _PER_CATEGORY_SETTINGS:
                outer, _, inner = name.partition(".")
                holder = values.get(outer) if inner else values
                if isinstance(holder, dict):
                    holder.pop(inner or outer, None)
            values.pop("model", None)
            return values

        mine = comparable(settings)
        root = self.path.parent
        others = sorted(p for p in root.iterdir() if p.is_dir() and p.name != self.category) if root.is_dir() else []
        for folder in others:
            path = folder / "settings.json"
            if not (path.is_file() and PredictionFolder(self.out_dir, folder.name).holds_predictions()):
                continue
            theirs = read_json_object(path, "settings")
            changed = first_difference(comparable(theirs), mine)
            if changed:
                name, there, now = changed
                raise EvalError(
                    f"{path}: this folder's {folder.name} predictions were made with other settings (field {name!r}: "
                    f"{there!r} there, {now!r} now for {self.category}); the tables would average both into one row: "
                    "use another --out for these settings"
                )
            if theirs.get("model") != settings.get("model"):
                log.warning(
                    "%s: this folder's %s predictions are named %r, these of %s %r: the tables give them separate rows",
                    path,
                    folder.name,
                    theirs.get("model"),
                    self.category,
                    settings.get("model"),
                )

    def check_data(self, datasets: Sequence, *, in_use: bool | None = None) -> None:
        """Refuse to mix predictions made on different data in one folder.

        ``data.json`` keeps, per split, the records file and its sha256
        (:meth:`~nemopose.data.PreparedDataset.records_digest`). A split evaluated before
        must have the same records, since a rerun resumes by image id and ids recur across
        datasets; a new split, or one without predictions yet, is (re)written (``in_use`` as
        in :meth:`check_settings`)."""
        path = self.path / "data.json"
        old = read_json_object(path, "splits") if path.is_file() else {}
        merged = dict(old)
        for dataset in datasets:
            entry = {"records": str(Path(dataset.records_file).resolve()), "sha256": dataset.records_digest()}
            before = old.get(dataset.split)
            # an entry without predictions (a run that failed before its first) is replaced
            held = self.holds_predictions(dataset.split) if in_use is None else in_use
            if isinstance(before, dict) and before.get("sha256") != entry["sha256"] and held:
                same_file = before.get("records") == entry["records"]
                raise EvalError(
                    f"{path}: the {dataset.split!r} predictions in this folder were made from "
                    + (
                        f"another version of {dataset.records_file} (it changed since: its sha256 differs)"
                        if same_file
                        else f"other records ({before.get('records')}) than {dataset.records_file}"
                    )
                    + "; use another --out"
                )
            merged[dataset.split] = entry
        if merged != old:
            path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_text(path, json.dumps(merged, indent=2, sort_keys=True) + "\n")


def merge_shards(out_dir, category: str, split: str, mode: str, order: Sequence[str] | None = None) -> Path:
    """:meth:`PredictionFolder.merge` of ``<out_dir>/predictions/<category>``: for the
    shards of a run started with explicit ``rank`` / ``world_size``, once all are done
    (EvalError while one still runs: it holds the folder's lock)."""
    with lock_out_dir(out_dir, "nemopose merge_shards"):
        return PredictionFolder(out_dir, category).merge(split, mode, order)


def lock_out_dir(out_dir, what: str, shared: bool = False):
    """The lock of an output folder (:class:`nemopose.locks.FolderLock`), held by one
    command for its whole run (``shared``: with the other processes of a manual split);
    EvalError naming the holder when another command writes there."""
    from ..locks import FolderLock

    return FolderLock.acquire(out_dir, what=what, shared=shared, error=EvalError)


def open_splits(data_root, category: str, splits: Sequence[str], crop_size, trained_on: str = "") -> list:
    """Every split's :class:`~nemopose.data.PreparedDataset`, all opened before any is
    evaluated, so that a misspelt split or a crop-size mismatch stops the run at once.

    ``crop_size`` (H, W) is the model's; ``trained_on`` ends the mismatch message (for
    example ``" of 'car'"``)."""
    from ..data import PreparedDataset

    if not splits:
        raise EvalError("no split to evaluate")
    datasets = []
    for split in splits:
        try:
            dataset = PreparedDataset(data_root, category, split, mesh_type=None)
        except PreparedFormatError as err:
            raise EvalError(str(err)) from err
        if tuple(dataset.image_size) != tuple(crop_size):
            raise EvalError(
                f"{dataset.records_file}: crops are {dataset.image_size[0]}x{dataset.image_size[1]} but the model "
                f"was trained on {crop_size[0]}x{crop_size[1]} crops{trained_on}"
            )
        if len(dataset) == 0:  # its table cells stay "-"
            log.warning(
                "%s holds no records: split %s of %s has nothing to evaluate (see the preparation's summary)",
                dataset.records_file,
                split,
                category,
            )
        datasets.append(dataset)
    return datasets


# -- the loop that fills a folder -------------------------------------------------------------


def shard_indices(n: int, rank: int, world_size: int) -> list[int]:
    """The dataset rows one process handles: ``i % world_size == rank``."""
    if world_size < 1 or not 0 <= rank < world_size:
        raise ValueError(f"expected 0 <= rank < world_size; got rank {rank}, world_size {world_size}")
    return list(range(rank, n, world_size))


@dataclass(frozen=True)
class Shard:
    """This process's part of a run: rank ``rank`` of ``world_size`` processes handles the
    images ``i % world_size == rank`` of every split (:func:`shard_indices`).

    ``group``: the processes form a torchrun group, so a step that fails on one rank stops
    every rank instead of leaving the others waiting. Processes of a run split without a
    group (explicit ranks, :attr:`manual`) start on their own: each checks the folder, and
    none merges (the caller does, once all are done)."""

    rank: int = 0
    world_size: int = 1
    group: bool = False

    @property
    def manual(self) -> bool:
        return not self.group and self.world_size > 1

    def on_every_rank(self, fn: Callable, *args):
        """``fn(*args)`` on every rank (no collectives inside); in a group, when it raises
        on any rank, every rank stops instead of waiting for that one."""
        if not self.group:
            return fn(*args)
        from ..engine.distributed import on_every_rank

        return on_every_rank(lambda: fn(*args))

    def on_rank0(self, fn: Callable, *args):
        """``fn(*args)`` on rank 0 alone (None elsewhere); in a group every rank stops when it raises."""
        if self.group:
            from ..engine.distributed import on_main

            return on_main(lambda: fn(*args))
        return fn(*args) if self.rank == 0 else None

    def check(self, fn: Callable, *args):
        """The folder check ``fn(*args)``: in a group on rank 0 (the others wait, and stop
        when it refuses); otherwise in every process, since manual shards start on their own."""
        return self.on_rank0(fn, *args) if self.group else fn(*args)


class Counts(NamedTuple):
    """Images of one split and mode in this process's shard: predicted now, and on file before."""

    solved: int
    skipped: int


#: ``predict(batch, todo)``: for ``todo`` ``{mode: positions in the batch that lack that
#: mode's prediction}`` (modes in order, none empty), yields ``(mode, rows)``: one row per
#: position, in order, each a JSON object holding the image's ``id``.
Predict = Callable[[dict, dict], Iterable[tuple[str, list]]]


@dataclass(frozen=True)
class PredictionLoop:
    """What is done -> what is left -> predict it in batches -> append the rows -> merge,
    for the splits of one :class:`PredictionFolder` (the module doc)."""

    folder: PredictionFolder
    shard: Shard = Shard()
    batch_size: int = 32
    num_workers: int = 2
    pin_memory: bool = False
    progress: bool = True

    def run(self, dataset, modes: Sequence[str], predict: Predict) -> dict[str, Counts]:
        """Fill the predictions of ``dataset`` (a :class:`~nemopose.data.PreparedDataset`,
        one split) for ``modes``: the images of this process's shard that lack a mode go
        through ``predict`` in batches, and its rows are appended to this rank's shard file
        as they come; then rank 0 merges the split's shard files (but for manual shards).

        Returns ``{mode: Counts}`` of this process's shard."""
        split, folder = dataset.split, self.folder
        ids = [r.id for r in dataset.records]
        mine = shard_indices(len(dataset), self.shard.rank, self.shard.world_size)
        done = {mode: folder.done_ids(split, mode) for mode in modes}
        for mode in modes:
            folder.refuse_foreign_ids(split, mode, done[mode], ids, dataset.records_file)
        todo = [i for i in mine if any(ids[i] not in done[mode] for mode in modes)]
        solved = dict.fromkeys(modes, 0)
        # on every rank, even one with nothing to do: in a group it is also the barrier
        # before rank 0 merges the shards
        self.shard.on_every_rank(self._predict, dataset, todo, done, predict, solved)
        if not self.shard.manual:
            self.shard.on_rank0(lambda: [folder.merge(split, mode, ids) for mode in modes])
        return {mode: Counts(solved[mode], sum(ids[i] in done[mode] for i in mine)) for mode in modes}

    def _predict(self, dataset, todo: list[int], done: dict[str, set], predict: Predict, solved: dict) -> None:
        """Predict the dataset rows ``todo`` for each mode they lack (``done``: each mode's
        ids on file), appending the rows; counts them in ``solved``."""
        if not todo:
            return
        from torch.utils.data import DataLoader, Subset

        from ..data import collate

        loader = DataLoader(
            Subset(dataset, todo),
            batch_size=self.batch_size,
            shuffle=False,
            num_workers=self.num_workers,
            collate_fn=collate,
            pin_memory=self.pin_memory,
        )
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(
                total=len(todo),
                desc=f"{self.folder.category} {dataset.split}",
                unit="img",
                disable=self.shard.rank != 0,
            )
        for batch in loader:
            wanted = {mode: [b for b, rid in enumerate(batch["id"]) if rid not in ids] for mode, ids in done.items()}
            for mode, rows in predict(batch, {mode: positions for mode, positions in wanted.items() if positions}):
                self.folder.append(dataset.split, mode, self.shard.rank, rows)
                solved[mode] += len(rows)
            if bar is not None:
                bar.update(len(batch["id"]))
        if bar is not None:
            bar.close()
