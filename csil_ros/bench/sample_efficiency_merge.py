"""
Seeds of earlier sample-efficiency batches, merged into a results folder's cells (`--merge`).

A results folder rarely outlives the session that ran it on this machine, while a cell's 5
seeds take several sessions: the aggregate.json a batch leaves (or its copy under
csil_ros/docs/) keeps every seed's scores (`per_seed`), so a later batch's cells can be
summarised over both batches' seeds instead of over each batch apart. An aggregate written
before per-seed scores were kept holds them only for its one-seed cells (whose median curve is
that seed's curve); its cells of two or more seeds cannot be split and are refused by name.
"""

import json
from pathlib import Path


class MergeError(ValueError):
    """An aggregate that cannot be merged into this results folder's cells."""


def cell_key(cell: dict) -> tuple:
    """Return the (task, demos, label) a cell of an aggregate is filed under."""
    return cell['task'], cell['demos'], cell['label']


def seed_record(scores, wall_s_per_100k_env_steps, resumed_at_steps, source: str) -> dict:
    """Return one seed's record: [(env_steps, score)], its wall, resume steps, where it is."""
    return {'scores': [tuple(point) for point in scores],
            'wall_s_per_100k_env_steps': wall_s_per_100k_env_steps,
            'resumed_at_steps': resumed_at_steps, 'source': source}


def seed_records(cell: dict, source: str) -> dict:
    """Return {seed: seed_record} of one aggregate cell; source is the aggregate's path."""
    resumed = {entry['seed']: entry['at_steps'] for entry in cell.get('resumed_seeds', [])}
    if 'per_seed' in cell:
        return {int(seed): seed_record(record['scores'], record['wall_s_per_100k_env_steps'],
                                       resumed.get(int(seed), []), source)
                for seed, record in cell['per_seed'].items()}
    if len(cell['seeds']) != 1:
        raise MergeError(
            f'{source}: cell {" ".join(map(str, cell_key(cell)))} has seeds {cell["seeds"]} '
            'but no per-seed scores (written before they were kept): its seeds cannot be '
            'merged one by one')
    seed = cell['seeds'][0]
    return {seed: seed_record(zip(cell['env_steps'], cell['median']),
                              cell['wall_s_per_100k_env_steps'], resumed.get(seed, []), source)}


def load_merged(paths, transport: str, overrides: list, wanted) -> dict:
    """
    Return {(task, demos, label): {seed: record}} of the aggregates at paths, for wanted cells.

    wanted: a predicate on (task, demos, label), so cells of other tasks in the same file (the
    by-demonstration aggregates hold several) are neither read nor refused. An aggregate of
    another transport or other overrides is refused: its runs learned something else. A seed
    found in two of the files is refused too (which one is the run would be a guess).
    """
    merged = {}
    for path in paths:
        aggregate = json.loads(Path(path).read_text())
        if aggregate['transport'] != transport or aggregate['overrides'] != overrides:
            raise MergeError(
                f'{path} was made with --transport {aggregate["transport"]} and overrides '
                f'{aggregate["overrides"] or "(none)"}; these runs are --transport {transport}'
                f' with {overrides or "(none)"}: only runs of one setting can be merged')
        for cell in aggregate['cells']:
            if not wanted(cell_key(cell)):
                continue
            records = merged.setdefault(cell_key(cell), {})
            for seed, record in seed_records(cell, str(path)).items():
                if seed in records:
                    raise MergeError(f'seed {seed} of {" ".join(map(str, cell_key(cell)))} is '
                                     f'in both {records[seed]["source"]} and {path}')
                records[seed] = record
    return merged
