"""Front RGB camera (CameraSensor): a pinhole camera on the ego that draws the town as CARLA's front camera
would see it. See sensor.py for what a frame is; scene.py builds the per-town assets (ground texture, static
boxes, windows) and holds the camera's colours; kernels.py holds the compiled per-frame passes and the layouts
they compile in."""
from .kernels import (HAZE_START, K_BUILDING, K_CABIN, K_LIGHT_HEAD, K_LIGHT_POLE, K_POLE, K_SIGN_POLE, K_TREE,
                      K_VEHICLE, K_WALKER, K_WHEELS, MAX_DISTANCE, NEAR, SHIFT, WINDOW_MAX_M, agent_table)
from .scene import (GROUND_PPM, LABEL_OBJECT, LABEL_SKY, MIP_FACTOR, RESP_GRASS, RESP_MARK, RESP_PUDDLE, RESP_ROAD,
                    RESP_WALK, FacadeStyle, StaticObjects, box_records, building_windows, face_shade,
                    graded_ground_texture, ground_texture, static_objects, static_records)
from .sensor import CULL_REUSE_M, CULL_REUSE_RAD, HALF_RES_M, MIP_SPLIT_M, CameraSensor, Look, StaticView

__all__ = [
    "CameraSensor", "Look", "StaticView", "StaticObjects", "FacadeStyle",
    "ground_texture", "graded_ground_texture", "static_objects", "static_records", "building_windows",
    "box_records", "face_shade", "agent_table",
    "GROUND_PPM", "MIP_FACTOR", "MIP_SPLIT_M", "HALF_RES_M", "MAX_DISTANCE", "HAZE_START", "NEAR", "WINDOW_MAX_M",
    "SHIFT", "CULL_REUSE_M", "CULL_REUSE_RAD",
    "LABEL_OBJECT", "LABEL_SKY", "RESP_GRASS", "RESP_WALK", "RESP_ROAD", "RESP_MARK", "RESP_PUDDLE",
    "K_BUILDING", "K_TREE", "K_POLE", "K_VEHICLE", "K_CABIN", "K_WHEELS", "K_WALKER", "K_LIGHT_POLE",
    "K_LIGHT_HEAD", "K_SIGN_POLE",
]
