"""lb-bag: show a bag, repair one whose recorder was killed, merge the bags of a run."""

from __future__ import annotations

from pathlib import Path
import sys

from lb_consensus.cli.errors import command, Parser, UsageError
from lb_consensus.bags import bag_info, merge, reindex, SCENARIO_KEYS

__all__ = ['main']


@command('lb-bag')
def main(argv: list[str] | None = None) -> int:
    """``lb-bag info|reindex PATH``: show a bag, or repair a killed one;
    ``merge OUT IN [IN ...]``: join the bags of one run recorded on several hosts."""
    parser = Parser(prog='lb-bag', description=__doc__)
    parser.add_argument('command', choices=['info', 'reindex', 'merge'])
    parser.add_argument('paths', type=Path, nargs='+', metavar='PATH',
                        help='the bag; for merge: OUT IN [IN ...]')
    args = parser.parse_args(argv)
    if args.command == 'merge' and len(args.paths) < 2:
        raise UsageError('merge: give OUT and at least one IN bag')
    if args.command != 'merge' and len(args.paths) != 1:
        raise UsageError(f'{args.command}: give one PATH')
    args.path = args.paths[0]
    if args.command == 'merge':
        result = merge(args.path, args.paths[1:])
        print(f'{result["path"]}: {result["messages_in"]} messages in, '
              f'{result["written"]} written, {result["duplicates"]} duplicates dropped')
        return 0
    if args.command == 'reindex':
        report = reindex(args.path)
        if not report.rewritten:
            print(f'{report.path}: complete, nothing to do')
        else:
            print(f'{report.path}: kept {report.chunks} chunks, {report.messages} messages; '
                  f'dropped {report.dropped_bytes} bytes'
                  + (f' ({report.reason})' if report.reason else ''))
        return 0
    info = bag_info(args.path)
    print(f'{info.path}: {info.message_count} messages, '
          f'{(info.end_time - info.start_time) / 1e9:.3f} s')
    for name, topic in sorted(info.topics.items()):
        print(f'  {name}  {topic.msgtype}  {topic.count}')
    if info.custom_data.get(SCENARIO_KEYS['name']):
        print(f'  scenario: {info.custom_data[SCENARIO_KEYS["name"]]}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
