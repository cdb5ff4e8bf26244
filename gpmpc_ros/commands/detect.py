"""`gpmpc detect IMAGE...`: AprilTag detections in image files, with the perception node's detector."""
from __future__ import annotations

import argparse
import json
import sys

import cv2
import numpy as np

from gpmpc_ros.perception.tags import Detections, TagDetector


def add_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of `gpmpc detect`; the defaults are the upstream reference settings (perception_node runs
    with `TagDetector`'s: decimation 2, edge refinement on), to compare photographs with upstream corners."""
    parser.add_argument('images', nargs='+', metavar='IMAGE', help='image files (any format OpenCV reads)')
    parser.add_argument('--family', default='tag36h11', help='tag family (default %(default)s)')
    parser.add_argument('--quad-decimate', type=float, default=1.0,
                        help='detect quads on an image this many times smaller, >= 1 (default %(default)s, the '
                             'reference; perception_node: 2)')
    parser.add_argument('--refine-edges', action=argparse.BooleanOptionalAction, default=False,
                        help='refit the quad edges on the full image (default off, the reference; perception_node: on)')
    parser.add_argument('--nthreads', type=int, default=1,
                        help='detector threads, >= 1 (default %(default)s)')
    parser.add_argument('--json', action='store_true', help='print JSON instead of a table')


def _as_records(detections: Detections) -> list[dict]:
    return [{'id': int(tag_id), 'corners': corners.tolist(), 'center': centre.tolist()}
            for tag_id, corners, centre in zip(detections.ids, detections.corners, detections.centers)]


def _table(results: list[dict]) -> str:
    lines = []
    for result in results:
        lines.append(f'{result["image"]}: {len(result["detections"])} tag(s)')
        lines.append(f'  {"id":>5}  {"center u":>9} {"center v":>9}  corners (u, v) [px]')
        for record in result['detections']:
            corners = '  '.join(f'({u:.2f}, {v:.2f})' for u, v in record['corners'])
            u, v = record['center']
            lines.append(f'  {record["id"]:>5}  {u:9.2f} {v:9.2f}  {corners}')
    return '\n'.join(lines)


def run(args: argparse.Namespace) -> int:
    """Detect tags in every image; an unreadable image is an error line and exit code 1."""
    detector = TagDetector(family=args.family, quad_decimate=args.quad_decimate,
                           refine_edges=args.refine_edges, nthreads=args.nthreads)
    results, failed = [], False
    for path in args.images:
        try:
            with open(path, 'rb') as file:
                encoded = np.frombuffer(file.read(), dtype=np.uint8)
        except OSError as exc:
            print(f'gpmpc detect: error: cannot read {path!r}: {exc.strerror}', file=sys.stderr)
            failed = True
            continue
        # Decoding straight to grey keeps a JPEG's luma, as the upstream reference detections do.
        grey = cv2.imdecode(encoded, cv2.IMREAD_GRAYSCALE) if encoded.size else None
        if grey is None:
            print(f'gpmpc detect: error: cannot decode {path!r} as an image', file=sys.stderr)
            failed = True
            continue
        results.append({'image': path, 'detections': _as_records(detector.detect(grey))})
    if args.json:
        print(json.dumps(results))
    elif results:
        print(_table(results))
    return 1 if failed else 0
