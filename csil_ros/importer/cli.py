"""
`ros2 run csil_ros import_demos` / `csil-ros import-demos`: rosbags -> a demonstration data set.

    import_demos BAG [BAG ...] --contract CONTRACT.yaml --output demos.safetensors

Each BAG is a rosbag2 folder (sqlite3 or mcap, split or not, compressed or not), a single .mcap
or .db3 file or a folder of them without metadata.yaml, or a ROS 1 .bag file. The output is a
csil_ros.core.data.DemonstrationSet in safetensors (arrays only, nothing in it can run code when
loaded, readable without csil_ros), with the contract, the source bags and the drop report in
its metadata. Exit status 0 on success, 1 when nothing could be imported or an input is bad,
2 for a wrong command line; errors are one readable message, never a traceback.
"""

import argparse
import os
from pathlib import Path
import sys

from csil_ros.contract.schema import ContractError, load_contract
from csil_ros.core.data import transitions_from_episodes
from csil_ros.importer.pipeline import import_bag
from csil_ros.importer.reader import BagError
from csil_ros.importer.report import dropped_lines, Report, summary
from tqdm import tqdm

IMPORTER_FORMAT = 'csil_ros.importer/1'


class ImportFailed(Exception):
    """Nothing usable came out of the bags; the text says why."""


def build_parser():
    """Return the command-line parser."""
    parser = argparse.ArgumentParser(
        prog='import_demos', description='Import demonstrations from rosbags through an '
        'interface contract into a csil_ros demonstration set (.safetensors).')
    parser.add_argument('bags', nargs='+', metavar='BAG',
                        help='rosbag2 folder, .mcap/.db3 file (or folder of them), or ROS 1 .bag')
    parser.add_argument('--contract', required=True, help='interface contract YAML')
    parser.add_argument('--output', '-o', required=True, help='output .safetensors file')
    parser.add_argument('--salvage', action='store_true',
                        help='import the intact episodes of damaged storage files and report '
                             'what was skipped (default: fail naming the damaged file)')
    parser.add_argument('--force', action='store_true', help='overwrite an existing output')
    parser.add_argument('--quiet', action='store_true', help='no progress bar')
    return parser


def import_demonstrations(bags, contract, salvage=False, progress=True):
    """Return (DemonstrationSet, Report, compiled contract) for `bags`; raise on failure."""
    report, episodes, compiled = Report(), [], None
    # disable=None: a bar on a terminal, no carriage-return clutter in logs and pipes.
    with tqdm(total=None, unit='msg', unit_scale=True, disable=None if progress else True,
              leave=False, file=sys.stderr, delay=0.5) as bar:
        for bag in bags:
            found, compiled = import_bag(bag, contract, report, salvage=salvage,
                                         progress=bar if progress else None)
            episodes += found
    if not episodes:
        reasons = '\n'.join(dropped_lines(report)) or '    (no episode windows were found)'
        raise ImportFailed(f'no episode could be imported from {len(bags)} bag(s):\n{reasons}')
    bounds = contract.bounds
    metadata = {
        'importer': IMPORTER_FORMAT, 'contract': contract.raw, 'contract_path': contract.source,
        'source_bags': [str(Path(b).resolve()) for b in bags],
        'observation_labels': compiled.labels, 'action_labels': compiled.action.labels,
        'action_low': list(bounds.low), 'action_high': list(bounds.high),
        'control_rate_hz': contract.control_rate_hz, 'drop_report': report.as_dict(),
        'episodes': report.kept}
    return transitions_from_episodes(episodes, metadata), report, compiled


def main(argv=None):
    """Run the importer; return the exit status."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exit_:  # argparse has printed the usage error or the help
        return exit_.code
    output = Path(args.output)
    try:
        if output.suffix != '.safetensors':
            raise ImportFailed(f'--output must end in .safetensors, got {output}')
        if output.exists() and not args.force:
            raise ImportFailed(f'{output} exists; pass --force to overwrite it')
        if not output.parent.is_dir():
            raise ImportFailed(f'the folder of --output, {output.parent}, does not exist')
        contract = load_contract(args.contract)
        data, report, compiled = import_demonstrations(
            args.bags, contract, salvage=args.salvage, progress=not args.quiet)
        partial = output.with_name(output.name + '.partial')
        data.save(partial)
        os.replace(partial, output)  # a reader never sees a half-written file
    except (BagError, ContractError, ImportFailed) as err:
        print(f'import_demos: error: {err}', file=sys.stderr)
        return 1
    except OSError as err:
        print(f'import_demos: error: cannot write {output}: {err.strerror or err}',
              file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print('import_demos: interrupted; nothing was written', file=sys.stderr)
        return 130
    print(summary(report, data, compiled.labels, compiled.action.labels, output))
    return 0


if __name__ == '__main__':
    sys.exit(main())
