"""Drawing of 3D boxes, bird's-eye views, ground-plane maps and ground attention.

Frames and units follow docs/conventions.md: boxes ``(N, 7)`` ``[x, y, z, l, h, w, ry]``
with the bottom centre in the camera frame (x right, y down, z forward, metres);
``cam2img`` a 3x3/3x4/4x4 intrinsic matrix of the image drawn on; images are BGR uint8
(OpenCV).  Every function returns a new image and never modifies its input.

Where a ``plane`` (the frame's ground plane ``(a, b, c, d)`` in the same camera) is
given, boxes are drawn **ground-aligned**: upright on the plane, heading projected onto
it (:func:`monogae.ground.ground_aligned_corners`, the Rope3D devkit's convention), and
the bird's-eye view is drawn in the ground frame's x-y plane
(:func:`monogae.ground.camera_to_ground_points`).  Without a plane the yaw-only
mmdet3d box is drawn (it leans by the camera's pitch) and the bird's-eye view is the
camera x-z plane.
"""
import numpy as np

# BGR colours per class index (Car, Pedestrian, Cyclist, Big_Vehicle, ...)
PALETTE = [(0, 200, 255), (255, 80, 80), (80, 255, 80), (255, 0, 255), (0, 255, 255),
           (255, 255, 0)]
GT_COLOR = (0, 255, 0)

_SHIFT = 4  # fractional bits of the line end points given to OpenCV
_SUB = 1 << _SHIFT
# edges of mmdet3d's corner order (see ``CameraInstance3DBoxes.corners``)
_EDGES = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4),
          (0, 4), (1, 5), (2, 6), (3, 7)]


def box_corners(boxes, plane=None):
    """Corners ``(N, 8, 3)`` (camera frame, mmdet3d's corner order) of bottom-centre
    camera boxes ``(N, 7)``: ground-aligned on ``plane`` ((4,) or (N, 4)) when given,
    else mmdet3d's yaw-only corners.  Boxes with NaN/inf values (a diverged model) get
    NaN corners instead of an error, so that drawing skips them."""
    import torch
    from mmdet3d.structures import CameraInstance3DBoxes
    if plane is not None:
        from monogae.ground import ground_aligned_corners
        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
        plane = np.asarray(plane, dtype=np.float64)
        ok = np.isfinite(boxes).all(1)
        out = np.full((len(boxes), 8, 3), np.nan)
        if ok.any():
            out[ok] = ground_aligned_corners(boxes[ok], plane if plane.ndim == 1 else plane[ok])
        return out
    boxes = np.asarray(boxes, dtype=np.float32).reshape(-1, 7)
    if len(boxes) == 0:
        return np.zeros((0, 8, 3), np.float32)
    return CameraInstance3DBoxes(torch.from_numpy(boxes)).corners.numpy()


def project(points, cam2img):
    """Project camera points ``(..., 3)`` to pixels ``(..., 2)`` and depths ``(...)``
    (:func:`monogae.ground.project_points` in float64; pixels of points at depth ~0
    are made finite, callers drop points with small depth)."""
    from monogae.ground import project_points
    uv, z = project_points(np.asarray(points, dtype=np.float64),
                           np.asarray(cam2img, dtype=np.float64))
    return np.nan_to_num(uv, nan=0.0, posinf=1e6, neginf=-1e6), z


def draw_boxes_3d(img, boxes, cam2img, colors=None, labels=None, thickness=2,
                  texts=None, plane=None):
    """Draw the wireframes of 3D boxes on an image.

    Boxes with a corner behind the camera (z < 0.1 m) are skipped.  The bottom face is
    drawn thicker, so that a person sees the boxes stand on the ground.  With ``plane``
    ((4,) or (N, 4) ground plane of ``img``'s camera) the boxes are drawn ground-aligned
    (:func:`box_corners`); ``plane=None`` draws the plain yaw-only boxes.
    """
    import cv2
    out = np.ascontiguousarray(img.copy())
    corners = box_corners(boxes, plane)
    uv, z = project(corners, cam2img)
    for i in range(len(corners)):
        if not np.isfinite(corners[i]).all() or not (z[i] >= 0.1).all():
            continue
        if colors is None:
            c = PALETTE[int(labels[i]) % len(PALETTE)] if labels is not None else GT_COLOR
        else:
            c = colors[i] if isinstance(colors, (list, tuple)) and \
                isinstance(colors[0], (list, tuple)) else colors
        # continuous pixels -> OpenCV's integer-centre coordinates (u - 0.5), drawn with
        # 4 fractional bits (shift=4) so that the lines are where the corners project
        sub = np.round((np.clip(uv[i], -1e5, 1e5) - 0.5) * _SUB).astype(np.int32)
        pts = np.floor(uv[i]).astype(np.int32)
        for a, b in _EDGES:
            bottom = a in (2, 3, 6, 7) and b in (2, 3, 6, 7)
            cv2.line(out, tuple(map(int, sub[a])), tuple(map(int, sub[b])), c,
                     thickness + (1 if bottom else 0), cv2.LINE_AA, _SHIFT)
        if texts is not None:
            top = pts[:, 1].argmin()
            cv2.putText(out, str(texts[i]), tuple(pts[top]), cv2.FONT_HERSHEY_SIMPLEX,
                        0.4, c, 1, cv2.LINE_AA)
    return out


def draw_boxes_2d(img, bboxes, color=(255, 255, 255), thickness=1):
    """Draw axis-aligned 2D boxes ``(N, 4)`` ``[x1, y1, x2, y2]``."""
    import cv2
    out = np.ascontiguousarray(img.copy())
    for b in np.asarray(bboxes, dtype=np.float64).reshape(-1, 4):
        cv2.rectangle(out, (int(b[0]), int(b[1])), (int(b[2]), int(b[3])), color, thickness)
    return out


def bev_footprints(boxes, plane=None):
    """Bottom faces ``(N, 4, 2)`` of camera boxes in the bird's-eye view: the camera
    x-z coordinates of the yaw-only boxes, or, with ``plane``, the ground-frame x-y
    coordinates of the ground-aligned boxes (ground frame: docs/conventions.md)."""
    c = box_corners(boxes, plane)
    if not len(c):
        return np.zeros((0, 4, 2))
    bottom = c[:, [2, 3, 7, 6]]  # bottom face, in order around it (mmdet3d corners)
    if plane is None:
        return bottom[..., [0, 2]]
    from monogae.ground import camera_to_ground_points
    plane = np.asarray(plane, dtype=np.float64)
    return camera_to_ground_points(bottom, plane if plane.ndim == 1 else plane[:, None])[..., :2]


def plot_bev(ax, gt_boxes=None, pred_boxes=None, pred_scores=None, x_range=(-40, 40),
             z_range=(0, 120), title="bird's-eye view", plane=None):
    """Plot GT (green) and predicted (red) box footprints from above.

    Without ``plane``: the yaw-only boxes in the camera x-z plane (``z_range`` is the
    camera z range).  With ``plane`` ((4,) ground plane of the boxes' camera): the
    ground-aligned boxes in the ground frame's x-y plane (origin under the camera, x the
    camera's x on the ground, y forward on the ground; ``z_range`` is then the ground y
    range).  The camera (its foot on the ground) is the black triangle at the origin.
    """
    def footprints(boxes):
        return bev_footprints(boxes, plane)

    for boxes, color, name in ((gt_boxes, 'tab:green', 'GT'), (pred_boxes, 'tab:red', 'pred')):
        if boxes is None or len(boxes) == 0:
            continue
        for k, fp in enumerate(footprints(boxes)):
            poly = np.concatenate([fp, fp[:1]], 0)
            ax.plot(poly[:, 0], poly[:, 1], color=color, lw=1.2,
                    label=name if k == 0 else None,
                    alpha=1.0 if pred_scores is None or name == 'GT'
                    else float(np.clip(0.3 + pred_scores[k], 0, 1)))
    ax.plot([0], [0], 'k^', ms=6)
    ax.set_xlim(*x_range)
    ax.set_ylim(*z_range)
    ax.set_aspect('equal')
    if plane is None:
        ax.set_xlabel('camera x (m, right)')
        ax.set_ylabel('camera z (m, forward)')
    else:
        ax.set_xlabel('ground x (m, right)')
        ax.set_ylabel('ground y (m, forward on the ground)')
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if gt_boxes is not None or pred_boxes is not None:
        ax.legend(loc='upper right', fontsize=7)


def plane_map_to_pose(plane_map):
    """Per-cell camera (height m, pitch deg, roll deg) of a plane map ``(4, H, W)``.

    Normals are re-normalised first (a predicted map is not unit-norm); the angles follow
    :func:`monogae.ground.plane_to_pose` (pitch > 0: camera looks down).
    """
    from monogae.ground import plane_to_pose
    m = np.moveaxis(np.asarray(plane_map, dtype=np.float64), 0, -1)
    n = np.linalg.norm(m[..., :3], axis=-1, keepdims=True).clip(1e-9)
    m = m / n
    m = np.where(m[..., 1:2] > 0, -m, m)
    h, pitch, roll = plane_to_pose(m, degrees=True)
    return np.asarray(h), np.asarray(pitch), np.asarray(roll)


def plot_ground_maps(fig, pred_map, gt_map=None, gt_mask=None, image=None):
    """Predicted plane map beside its target, as camera height / pitch / roll per cell.

    ``pred_map``/``gt_map``: ``(4, Hg, Wg)`` plane maps or ``(1, Hg, Wg)`` depth maps.
    """
    rows = []
    pred_map = np.asarray(pred_map)
    if pred_map.shape[0] == 1:
        names = ['ground depth (m)']
        rows.append(('prediction', [pred_map[0]]))
        if gt_map is not None:
            rows.append(('target', [np.asarray(gt_map)[0]]))
    else:
        names = ['camera height d (m)', 'pitch (deg)', 'roll (deg)']
        rows.append(('prediction', list(plane_map_to_pose(pred_map))))
        if gt_map is not None:
            rows.append(('target', list(plane_map_to_pose(gt_map))))
    ncols = len(names)
    axes = fig.subplots(len(rows), ncols, squeeze=False)
    for j in range(ncols):
        vals = [r[1][j] for r in rows]
        if gt_mask is not None and len(rows) > 1:
            vmin = np.nanpercentile(vals[1][np.asarray(gt_mask, bool)], 1) \
                if np.asarray(gt_mask).any() else None
            vmax = np.nanpercentile(vals[1][np.asarray(gt_mask, bool)], 99) \
                if np.asarray(gt_mask).any() else None
        else:
            vmin = vmax = None
        for i, (name, row) in enumerate(rows):
            ax = axes[i, j]
            im = ax.imshow(row[j], cmap='viridis', vmin=vmin, vmax=vmax)
            ax.set_title(f'{name}: {names[j]}', fontsize=8)
            ax.axis('off')
            fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
    return axes


def overlay_attention(img, attn, grid_shape, alpha=0.55):
    """Overlay one query's ground cross-attention ``(Hg*Wg,)`` on an image (BGR)."""
    import cv2
    h, w = img.shape[:2]
    a = np.asarray(attn, dtype=np.float32).reshape(grid_shape)
    a = (a - a.min()) / max(float(a.max() - a.min()), 1e-12)
    heat = cv2.applyColorMap((a * 255).astype(np.uint8), cv2.COLORMAP_JET)
    heat = cv2.resize(heat, (w, h), interpolation=cv2.INTER_NEAREST)
    return cv2.addWeighted(np.ascontiguousarray(img), 1 - alpha, heat, alpha, 0)
