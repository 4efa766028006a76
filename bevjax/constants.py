"""Constants shared by the model, the data pipeline and evaluation (plain Python).

Imports nothing, so data-loading workers and eval scripts can use them without numpy or
JAX. The detection class order lives with the other dataset names in
`bevjax.data.common` (`CLASS_NAMES`).
"""

# The BEV range in metres: (x_min, y_min, z_min, x_max, y_max, z_max).
PC_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
# Detections whose centre falls outside this range are dropped when decoding.
POST_CENTER_RANGE = (-61.2, -61.2, -10.0, 61.2, 61.2, 10.0)

# The nuScenes detection summary, in the devkit's order.
METRIC_KEYS = ("NDS", "mAP", "mATE", "mASE", "mAOE", "mAVE", "mAAE")

# Channels of the BEV segmentation masks `[5, H, W]` (ground truth and the seg head).
SEG_CLASSES = ("car", "vehicles", "road", "lane", "ped_crossing")
