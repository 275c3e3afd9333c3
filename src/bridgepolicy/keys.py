"""The names of a batch's entries, shared by the dataset, the policies, the evaluator and the server.

    observation.state        (B, To, Ds)     the robot state of the last n_obs_steps frames
    observation.point_cloud  (B, To, N, C)   their point clouds, xyz first (C = 3, or 6 with colour)
    observation.image        (B, To, H, W, 3) their RGB images, values in [0, 255] (the heads that read images)
    action                   (B, H, Da)      the action chunk (training only)

For one control step (``select_action``, ``PolicyClient.act``) the observation may drop the To axis.
"""

STATE = "observation.state"
POINT_CLOUD = "observation.point_cloud"
IMAGE = "observation.image"
ACTION = "action"
OBSERVATION_KEYS = (STATE, POINT_CLOUD, IMAGE)
