"""Pictures of one frame: 3D boxes on the image, bird's-eye view, ground map, attention."""
import os
import os.path as osp

import numpy as np

from .draw import (draw_boxes_3d, overlay_attention, plot_bev, plot_ground_maps)


def _np(x):
    if x is None:
        return None
    if hasattr(x, 'tensor'):  # mmdet3d box structures
        x = x.tensor
    if hasattr(x, 'detach'):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def render_sample(out_dir, name, img, cam2img, pred_boxes=None, pred_scores=None,
                  pred_labels=None, gt_boxes=None, pred_ground_map=None,
                  gt_ground_map=None, gt_ground_mask=None, ground_attn=None,
                  attn_grid=None, score_thr=0.2, class_names=None, num_queries_shown=4,
                  plane=None, ground_aligned=True, draw_scale=None):
    """Write the pictures of one frame under ``out_dir`` and return their paths.

    Args:
        img: BGR uint8 image the boxes are drawn on (the original image).
        cam2img: intrinsics of ``img``.
        pred_boxes / gt_boxes: ``(N, 7)`` bottom-centre camera boxes in ``img``'s camera.
        plane: ``(4,)`` ground plane (``denorm``) of ``img``'s camera, or None.
        ground_aligned: with a ``plane``, draw the boxes upright on it and the
            bird's-eye view in the ground frame (default); False draws the plain
            yaw-only boxes and the camera x-z view.
        pred_ground_map / gt_ground_map: ``(C, Hg, Wg)`` maps (plane or depth).
        ground_attn: ``(Q, Hg * Wg)`` ground cross-attention of the shown queries, in
            the order of ``pred_boxes`` (the highest-scoring first).
        attn_grid: ``(Hg, Wg)`` of the attention maps.
        score_thr: predictions are drawn where ``pred_scores`` >= ``score_thr`` (the
            hook passes the class probability, ``monogae.models.head.threshold_scores``).
        draw_scale: the boxes picture is drawn on the image resized by this factor
            (and ``cam2img`` scaled with it); None: 2 for images narrower than 800 px
            (the synthetic 480x270 frames), else 1.
    Returns:
        dict kind -> path of the PNGs written.
    """
    import cv2
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    os.makedirs(out_dir, exist_ok=True)
    paths = {}
    pred_boxes, pred_scores, pred_labels = _np(pred_boxes), _np(pred_scores), _np(pred_labels)
    gt_boxes = _np(gt_boxes)
    plane = _np(plane) if ground_aligned else None
    if plane is not None:
        plane = plane.astype(np.float64).reshape(4)
    keep = None
    if pred_boxes is not None and len(pred_boxes):
        keep = np.ones(len(pred_boxes), bool) if pred_scores is None \
            else pred_scores >= score_thr
    if draw_scale is None:
        draw_scale = 2.0 if img.shape[1] < 800 else 1.0
    canvas, cam_draw = img, np.asarray(cam2img, np.float64)
    if draw_scale != 1.0:
        canvas = cv2.resize(img, None, fx=draw_scale, fy=draw_scale,
                            interpolation=cv2.INTER_LINEAR)
        cam_draw = cam_draw.copy()
        cam_draw[:2] *= draw_scale
    if gt_boxes is not None and len(gt_boxes):
        canvas = draw_boxes_3d(canvas, gt_boxes, cam_draw, colors=(0, 255, 0),
                               thickness=1, plane=plane)
    if keep is not None and keep.any():
        texts = None
        if pred_labels is not None:
            texts = [(class_names[int(l)] if class_names else str(int(l))) +
                     (f' {s:.2f}' if pred_scores is not None else '')
                     for l, s in zip(pred_labels[keep],
                                     pred_scores[keep] if pred_scores is not None
                                     else [0] * int(keep.sum()))]
        canvas = draw_boxes_3d(canvas, pred_boxes[keep], cam_draw,
                               labels=pred_labels[keep] if pred_labels is not None else None,
                               colors=None if pred_labels is not None else (0, 0, 255),
                               texts=texts, plane=plane)
    paths['boxes'] = osp.join(out_dir, f'{name}_boxes.png')
    cv2.imwrite(paths['boxes'], canvas)

    fig, ax = plt.subplots(figsize=(5, 6))
    plot_bev(ax, gt_boxes, pred_boxes[keep] if keep is not None else None,
             pred_scores[keep] if keep is not None and pred_scores is not None else None,
             title=f"{name}: bird's-eye view (green GT, red prediction)"
             + (', ground frame' if plane is not None else ''), plane=plane)
    paths['bev'] = osp.join(out_dir, f'{name}_bev.png')
    fig.savefig(paths['bev'], dpi=90, bbox_inches='tight')
    plt.close(fig)

    if pred_ground_map is not None:
        fig = plt.figure(figsize=(12, 5))
        plot_ground_maps(fig, _np(pred_ground_map), _np(gt_ground_map), _np(gt_ground_mask))
        fig.suptitle(f'{name}: ground map (prediction vs target)')
        paths['ground'] = osp.join(out_dir, f'{name}_ground.png')
        fig.savefig(paths['ground'], dpi=80, bbox_inches='tight')
        plt.close(fig)

    if ground_attn is not None and attn_grid is not None:
        attn = _np(ground_attn)
        k = min(num_queries_shown, len(attn))
        if k:
            fig, axes = plt.subplots(1, k, figsize=(4 * k, 3), squeeze=False)
            for q in range(k):
                over = overlay_attention(img, attn[q], attn_grid)
                if pred_boxes is not None and q < len(pred_boxes):
                    over = draw_boxes_3d(over, pred_boxes[q:q + 1], cam2img,
                                         colors=(255, 255, 255), thickness=1,
                                         plane=plane)
                axes[0, q].imshow(over[..., ::-1])
                title = f'query {q}'
                if pred_scores is not None and q < len(pred_scores):
                    title += f' (score {pred_scores[q]:.2f})'
                else:
                    title += ' (no detection)'
                axes[0, q].set_title(title, fontsize=8)
                axes[0, q].axis('off')
            fig.suptitle(f'{name}: ground cross-attention of the top queries')
            paths['attention'] = osp.join(out_dir, f'{name}_attention.png')
            fig.savefig(paths['attention'], dpi=80, bbox_inches='tight')
            plt.close(fig)
    return paths
