#!/usr/bin/env python
"""Render the bundled sample scene: a textured box on a textured floor, seen from a ring arc.

Real images that SIFT works on, made here from known cameras, with their ground truth as a
COLMAP text model (gt_colmap/): procedural multi-scale textures (blurred noise plus random
discs and rectangles) on the planes of the scene, rendered with OpenCV homographies at twice
the output size and downsampled (anti-aliasing). Visibility is exact without a z-buffer: the
floor is drawn first and the box is convex above it (back faces culled), so nothing drawn
later is ever behind something drawn earlier.

Deterministic: the same --seed gives the same images (PNG, lossless).

    python scripts/make_sample_scene.py --output sample_scenes/box
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import cv2
import numpy as np

WIDTH, HEIGHT, FOCAL = 640, 480, 560.0


def texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """A grey texture with structure at many scales (blobs and corners for SIFT)."""
    image = np.zeros((size, size), np.float32)
    for sigma, weight in ((size / 16, 0.8), (size / 64, 0.6), (size / 256, 0.4)):
        noise = rng.standard_normal((size, size)).astype(np.float32)
        noise = cv2.GaussianBlur(noise, (0, 0), sigma)
        image += weight * noise / (noise.std() + 1e-6)
    image = (image - image.min()) / (image.max() - image.min()) * 120 + 60
    for _ in range(size // 6):
        center = tuple(int(v) for v in rng.integers(0, size, 2))
        radius = int(rng.integers(size // 150 + 2, size // 25 + 3))
        shade = float(rng.integers(0, 256))
        if rng.random() < 0.5:
            cv2.circle(image, center, radius, shade, -1, lineType=cv2.LINE_AA)
        else:
            corner = (center[0] + radius, center[1] + int(radius * rng.uniform(0.5, 2)))
            cv2.rectangle(image, center, corner, shade, -1, lineType=cv2.LINE_AA)
    return np.clip(image, 0, 255).astype(np.uint8)


def look_at(center: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R, t) of a camera at ``center`` looking at ``target``, z up in world."""
    forward = target - center
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.array([0.0, 0.0, 1.0]))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rotation = np.stack([right, down, forward])  # rows: camera x, y, z axes in world
    return rotation, -rotation @ center


def planes() -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(origin, u axis, v axis) of the floor and the five visible faces of the box."""
    floor = (np.array([-2.5, -2.5, 0.0]), np.array([5.0, 0, 0]), np.array([0, 5.0, 0]))
    s, h = 0.6, 1.0  # half width, height of the box
    faces = [
        (np.array([-s, -s, h]), np.array([2 * s, 0, 0]), np.array([0, 2 * s, 0])),   # top
        (np.array([-s, -s, h]), np.array([0, 2 * s, 0]), np.array([0, 0, -h])),      # x = -s
        (np.array([s, s, h]), np.array([0, -2 * s, 0]), np.array([0, 0, -h])),       # x = +s
        (np.array([s, -s, h]), np.array([-2 * s, 0, 0]), np.array([0, 0, -h])),      # y = -s
        (np.array([-s, s, h]), np.array([2 * s, 0, 0]), np.array([0, 0, -h])),       # y = +s
    ]
    return [floor] + faces


def render(textures, rotation, translation) -> np.ndarray:
    scale = 2
    k = np.array([[FOCAL, 0, WIDTH / 2], [0, FOCAL, HEIGHT / 2], [0, 0, 1.0]])
    # COLMAP's pixel centres are at +0.5; the 2x render's pixel i has centre (i + 0.5) / 2.
    to_render = np.array([[scale, 0, -0.5], [0, scale, -0.5], [0, 0, 1.0]])
    canvas = np.zeros((HEIGHT * scale, WIDTH * scale), np.float32)
    sky = np.linspace(200, 170, HEIGHT * scale, dtype=np.float32)[:, None]
    canvas[:] = sky
    center = -rotation.T @ translation
    for index, ((origin, u, v), tex) in enumerate(zip(planes(), textures)):
        normal = np.cross(u, v)
        if index > 0 and np.dot(normal, center - origin) <= 0:
            continue  # back face of the box
        size = tex.shape[0]
        h = k @ np.column_stack([rotation @ u / size, rotation @ v / size,
                                 rotation @ origin + translation])
        h = to_render @ h
        corners = np.array([origin, origin + u, origin + v, origin + u + v])
        if np.any((corners @ rotation.T + translation)[:, 2] <= 0.05):
            continue
        shade = (1.0, 0.95, 0.8, 0.7, 0.85, 0.75)[index]
        warped = cv2.warpPerspective(tex.astype(np.float32) * shade, h,
                                     (WIDTH * scale, HEIGHT * scale), flags=cv2.INTER_LINEAR)
        mask = cv2.warpPerspective(np.ones_like(tex, np.float32), h,
                                   (WIDTH * scale, HEIGHT * scale), flags=cv2.INTER_LINEAR)
        canvas = canvas * (1 - mask) + warped
    image = cv2.resize(canvas, (WIDTH, HEIGHT), interpolation=cv2.INTER_AREA)
    return np.clip(image, 0, 255).astype(np.uint8)


def rotation_to_quaternion(r: np.ndarray) -> np.ndarray:
    """(w, x, y, z) of a rotation matrix."""
    w = np.sqrt(max(0.0, 1 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    x = np.copysign(np.sqrt(max(0.0, 1 + r[0, 0] - r[1, 1] - r[2, 2])) / 2, r[2, 1] - r[1, 2])
    y = np.copysign(np.sqrt(max(0.0, 1 - r[0, 0] + r[1, 1] - r[2, 2])) / 2, r[0, 2] - r[2, 0])
    z = np.copysign(np.sqrt(max(0.0, 1 - r[0, 0] - r[1, 1] + r[2, 2])) / 2, r[1, 0] - r[0, 1])
    return np.array([w, x, y, z])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--output", type=Path, default=Path("sample_scenes/box"))
    parser.add_argument("--num_images", type=int, default=10)
    parser.add_argument("--arc_degrees", type=float, default=180.0)
    parser.add_argument("--seed", type=int, default=7)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    textures = [texture(rng, 2048)] + [texture(rng, 768) for _ in range(5)]
    shutil.rmtree(args.output, ignore_errors=True)
    (args.output / "images").mkdir(parents=True)
    (args.output / "gt_colmap").mkdir(parents=True)
    target = np.array([0.0, 0.0, 0.4])
    lines = []
    for i in range(args.num_images):
        angle = np.radians(-args.arc_degrees / 2
                           + args.arc_degrees * i / max(1, args.num_images - 1))
        center = np.array([4.2 * np.cos(angle), 4.2 * np.sin(angle), 2.4 + 0.3 * np.sin(3 * angle)])
        rotation, translation = look_at(center, target)
        name = f"{i:04d}.png"
        cv2.imwrite(str(args.output / "images" / name), render(textures, rotation, translation),
                    [cv2.IMWRITE_PNG_COMPRESSION, 9])
        q = rotation_to_quaternion(rotation)
        lines.append(f"{i + 1} {' '.join(f'{v:.12f}' for v in q)} "
                     f"{' '.join(f'{v:.12f}' for v in translation)} 1 {name}\n\n")
    gt = args.output / "gt_colmap"
    (gt / "cameras.txt").write_text(
        "# Camera list with one line of data per camera:\n"
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
        f"1 PINHOLE {WIDTH} {HEIGHT} {FOCAL} {FOCAL} {WIDTH / 2} {HEIGHT / 2}\n")
    (gt / "images.txt").write_text(
        "# Image list with two lines of data per image:\n"
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n"
        "#   POINTS2D[] as (X, Y, POINT3D_ID)\n"
        + "".join(lines))
    (gt / "points3D.txt").write_text("# 3D point list (empty: poses only)\n")
    print(f"wrote {args.num_images} images and gt_colmap/ to {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
