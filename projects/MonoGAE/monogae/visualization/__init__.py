"""Visualisation: 3D boxes, bird's-eye view, ground maps, ground attention."""
from .draw import (bev_footprints, box_corners, draw_boxes_2d, draw_boxes_3d,
                   overlay_attention, plot_bev, plot_ground_maps, project)
from .hook import MonoGAEVisualizationHook, original_plane
from .sample import render_sample

__all__ = ['bev_footprints', 'box_corners', 'draw_boxes_2d', 'draw_boxes_3d', 'overlay_attention',
           'plot_bev', 'plot_ground_maps', 'project', 'render_sample',
           'MonoGAEVisualizationHook', 'original_plane']
