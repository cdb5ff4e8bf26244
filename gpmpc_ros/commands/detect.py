"""`gpmpc detect IMAGE...`: AprilTag detections in image files, with the perception node's detector."""
from __future__ import annotations

import argparse
import json

import cv2
import numpy as np

from gpmpc_ros.cli import check_option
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


def _read_grey(path: str) -> np.ndarray:
    """The image file at `path` in grey, or a ValueError naming it."""
    try:
        with open(path, 'rb') as file:
            encoded = np.frombuffer(file.read(), dtype=np.uint8)
    except OSError as exc:
        raise ValueError(f'cannot read {path!r}: {exc.strerror}') from None
    # Decoding straight to grey keeps a JPEG's luma, as the upstream reference detections do.
    grey = cv2.imdecode(encoded, cv2.IMREAD_GRAYSCALE) if encoded.size else None
    if grey is None:
        raise ValueError(f'cannot decode {path!r} as an image')
    return grey


def run(args: argparse.Namespace) -> int:
    """Detect tags in every image. Options and every image are checked first: a bad one is one error line
    naming it, exit 2, and nothing on stdout (before, exit 1 after the other images' results)."""
    check_option('--quad-decimate', args.quad_decimate, at_least=1.0)
    check_option('--nthreads', args.nthreads, at_least=1)
    images = [(path, _read_grey(path)) for path in args.images]
    detector = TagDetector(family=args.family, quad_decimate=args.quad_decimate,
                           refine_edges=args.refine_edges, nthreads=args.nthreads)
    results = [{'image': path, 'detections': _as_records(detector.detect(grey))} for path, grey in images]
    print(json.dumps(results) if args.json else _table(results))
    return 0
