"""One vocabulary of TensorDict keys shared by envs, datasets, modules and losses (docs/architecture.md, "Keys")."""

AGENT_POS = "agent_pos"  # [S] f32 proprioception
STATE = "observation"  # [D] f32 raw env state vector (experts read it; policies do not)
POINT_CLOUD = "point_cloud"  # [N, 3] f32 world-frame xyz
DEPTH = "depth"  # [H, W] f32 metric depth of the global camera (dropped after DepthToPointCloud)
WRIST_IMAGE = "wrist_image"  # [3, H, W] uint8
PIXELS = "pixels"  # [3, H, W] uint8 global RGB
ACTION = "action"  # [A] f32
ACTION_CHUNK = "action_chunk"  # [16, A] f32 predicted chunk
ACTION_IS_PAD = "action_is_pad"  # [16] bool
PCD_CENTERS = "pcd_centers"  # [G, 3]
PCD_GROUPS = "pcd_groups"  # [G, k, 3]
LATENT = "latent"  # [K, Dz]
SUCCESS = "success"  # [1] bool
OBJECTS_PLACED = "objects_placed"  # [1] int64 progress of the long-horizon task (envs/multi_pick_place.py)
PROTECTIVE_STOP = "protective_stop"  # [1] bool, set by envs.protective_stop.ProtectiveStop on the step it ends
EPISODE = "episode"  # [] int64 trajectory id (TorchRL traj_key)
DONE = "done"
TERMINATED = "terminated"
TRUNCATED = "truncated"
REWARD = "reward"

# Intermediate features written by encoders
LOCAL_FEATURE = "pcd_local_feature"  # [F_l]
CENTER_FEATURE = "pcd_center_feature"  # [F_c]
WRIST_FEATURE = "wrist_feature"  # [F_w]
OBS_FEATURE = "obs_feature"  # [F] global conditioning vector for baselines (DP3-style)

# Intermediate keys of the CoLA-Flow chunk policy (colaflow/runtime/stages.py)
AGENT_POS_NORM = "agent_pos_norm"  # [To, S] agent_pos min-max normalised to [-1, 1]
ACTION_CHUNK_NORM = "action_chunk_norm"  # [16, A] normalised chunk (decoder output / VAE target)
LATENT_MEAN = "latent_mean"  # [K, Dz] posterior mean of the latent action encoder
LATENT_STD = "latent_std"  # [K, Dz] posterior std

# Written by TorchRL's MultiStepActorWrapper (the ChunkExecutor) and read back by a policy that re-plans
CHUNK_COUNTER = "counter"  # [1] int32 actions of the cached chunk taken so far
IS_INIT = "is_init"  # [1] bool InitTracker's flag: the first step of an episode

# Inputs of the loss modules (colaflow/objectives/, docs/architecture.md "Keys")
ACTION_CHUNK_RECON = "action_chunk_recon"  # [16, A] decoded (normalised) chunk in autoencoder training
TARGET = "target"  # data a generative objective learns to produce: normalised chunk or scaled latent
CONDITION = "condition"  # global condition: [F] tensor, or a TensorDict of named features
LATENT_REG = "latent_regularizer"  # [] autoencoder regulariser (KL or VQ commitment), unweighted
GRIPPER_LOGITS = "gripper_logits"  # [16, G] the decoder's gripper head: closed-vs-open logit per step (gripper_head)
GRIPPER_CLOSED = "gripper_closed"  # [16, G] bool the demo's gripper command on the closed side (gripper_head target)
