# Parameters of rgbd_pose's pose_node (README, "Node interface", has types and ranges):
#   ros2 run rgbd_pose pose_node --ros-args --params-file config/pose_node.yaml
# The section is "/**" (any node name), like -p, so -p given after --params-file wins
# and a renamed node (-r __node:=left_pose) still reads it. A "pose_node:" section
# would beat every -p override.
/**:
  ros__parameters:
    # lifecycle-managed mode: wait for configure/activate transitions instead of starting active (read at configure)
    managed: false
    # checkpoint directory with pose.pt (and seg.pt); empty = the shipped checkpoints/demo (read at configure)
    checkpoint: ""
    # inference device (read at configure)
    device: "auto"
    # CPU threads for torch; 0 = one fewer than the CPU cores, at least 1 (read at configure)
    torch_threads: 0
    # network precision fp32 | bf16 | fp16 (CUDA only), NHWC layout, torch.compile mode (read at configure)
    precision: fp32
    channels_last: false
    compile: none
    # comma-separated object names to publish; empty = every object of the checkpoint (read at configure)
    objects: ""
    # colour image (sensor_msgs/Image) (read at configure)
    rgb_topic: "rgb/image_rect_color"
    # depth registered to the colour image: 16UC1 mm or 32FC1 m (read at configure)
    depth_topic: "depth_registered/image_rect"
    # CameraInfo of the colour image; the latest one is used (read at configure)
    camera_info_topic: "rgb/camera_info"
    # take instances from mask_topic instead of the segmentation network (read at configure)
    use_external_mask: false
    # label image (mono8/mono16/16UC1): pixel value = BOP obj_id, 0 = background; each connected region is one instance (read at configure)
    mask_topic: "/segmentation/labels"
    # use CameraInfo.P (image_rect) instead of K (read at configure)
    rectified: false
    # approximate-time sync: largest stamp difference within a set [s]
    sync_slop: 0.02
    # approximate-time sync: messages kept per input
    sync_queue_size: 10
    # publish a pose only when the chosen anchor's sigma is at most this
    max_sigma: 0.5
    # publish a pose only when the voting inlier ratio is at least this
    min_inlier_ratio: 0.2
    # publish a pose only when its segmented region's score (the mean probability of its class over the mask) is at least this; external masks score 1 (docs/node.md)
    min_seg_score: 0.6
    # publish a pose only when its confidence (the probability that it is right, from how the posed model fits the depth and the mask: the checkpoint's confidence.json, model/inference/confidence.py) is at least this; 0 = off, and a checkpoint without confidence.json needs 0
    min_confidence: 0.5
    # diagnostics: WARN for a published object whose sigma is above this
    warn_sigma: 0.15
    # diagnostics: WARN for a published object whose inlier ratio is below this
    warn_inlier_ratio: 0.5
    # skip instances with fewer mask pixels of valid depth
    min_points: 30
    # drop segmented regions smaller than this [px]
    min_area: 100
    # a class is an object of its segmented region when its pixels' mean probability reaches this (0 = every class)
    seg_min_conf: 0.35
    # most instances per frame (highest segmentation score first)
    max_instances: 20
    # RANSAC centre hypotheses per round
    vote_hyps_per_round: 128
    # RANSAC rounds at most (early stop on a stable centre)
    vote_max_rounds: 20
    # cosine between a point's vector and the direction to the centre for it to count as an inlier
    vote_inlier_threshold: 0.99
    # ICP from each of the k lowest-sigma anchors and keep the best depth fit (docs/refine.md); 0 = the lowest sigma alone, as in the paper
    verify_top_k: 10
    # drop mask pixels whose depth is farther than this many object diameters from the mask's median depth (a mask bleeding onto the table or a neighbour); 0 = off
    depth_gate: 0.5
    # skip a segmented region whose points spread wider across the view than this many object diameters (a patch of floor or a larger distractor named as the object; docs/robustness.md); 0 = off
    size_gate: 1.5
    # ICP steps per hypothesis (0 = none)
    icp_iters: 5
    # ICP and verification: point-to-plane on the model's surface normals, scored against the surface, or point-to-point, scored against the points (docs/refine.md)
    icp_mode: plane
    # verification: the kept pose turned by 360/n degree steps about each of the model's principal axes makes 3 (n-1) twin hypotheses, which compete with it (docs/refine.md); 0 = off
    twin_steps: 8
    # verification: only the k twins that fit best as they are get ICP (0 = all of them: about 1.4x the refinement's CPU time at twin_steps 8)
    twin_keep: 4
    # more ICP steps for the kept hypothesis only (docs/refine.md; 0 = none)
    polish_iters: 10
    # verification: add this x refine_trunc x the fraction of model points a hypothesis puts in front of the observed depth (surface where the camera saw through; docs/refine.md); 0 = the depth fit alone
    free_space_weight: 1.0
    # free-space test: a model point counts when the observed depth is more than this behind it [m]
    free_space_tol: 0.01
    # free-space test: read the nearest depth within this many pixels (a right pose's rim, a few pixels off, does not see the background)
    free_space_margin_px: 4
    # ICP / fit: observed points farther than this from the model are ignored [m]
    refine_trunc: 0.02
    # reject larger images (width x height) as they arrive, before they are queued or decoded
    max_image_pixels: 16777216
    # depth beyond this [m] (and below 1 mm, negative, NaN, inf) is invalid (0)
    max_depth_m: 10.0
    # a depth image with fewer valid pixels than this fraction (and than min_points) is refused as it arrives
    min_valid_depth_fraction: 0.1
    # larger frames are scaled down to this many pixels after decoding; the segmentation input is at most this
    max_working_pixels: 1228800
    # drop a frame whose header stamp is older than this by the node's clock [ms]; 0 = off (clocks not in step)
    max_age_ms: 1000.0
    # /diagnostics: WARN "no input", naming the silent topics, after this long without a synchronised frame [s]
    stale_after_s: 2.0
    # track: follow published instances by ICP between detections; detect: the whole pipeline every frame
    mode: track
    # mode track: detect again after this long [s], to find objects that came into view and correct the tracks
    redetect_period_s: 2.0
    # mode track: re-detections beside the tracks instead of on the frame path
    background_detection: false
    # background_detection: the detector in a child process (true) or on a thread of this one
    detector_process: true
    # mode track: ICP steps per tracked instance and frame
    track_icp_iters: 5
    # mode track: lost when the depth points lie farther than this from the model's surface [m]
    track_max_residual: 0.006
    # mode track: lost when the model explains less of the depth points around it
    track_min_inlier_fraction: 0.6
    # poses per instance in ~/detections: the kept one, then distinct next-best ones with their confidence
    hypotheses_per_detection: 1
    # detection: depth regions above the support plane that the segmentation leaves out join its proposals (off:
    # docs/robustness.md, "Depth proposals")
    depth_proposals: false
    # detection: such a region is posed as each of its this many most probable objects, the surest kept
    depth_proposal_classes: 4
    # detection: such a region only when the segmentation thinks it at least this likely an object
    depth_proposal_min_objectness: 0.5
    # instance ids: a published instance continues the last frames' instance within this many diameters
    id_gate: 0.5
    # instance ids: an instance unseen for longer than this [s] is forgotten
    id_grace_s: 1.0
    # on demand: process only the frames ~/estimate (std_srvs/Trigger) calls ask for
    trigger_mode: false
    # how long an ~/estimate call waits for the next synchronised frame to be processed [s]
    trigger_timeout_s: 5.0
    # broadcast each published instance on /tf (child frame <tf_prefix><object>_<instance id>)
    publish_tf: false
    # the /tf child frames' prefix
    tf_prefix: rgbd_pose/
    # publish ~/markers (MarkerArray of the meshes at their poses)
    publish_markers: false
    # publish ~/debug_image (projected model points and axes)
    publish_debug: false
    # seconds between /diagnostics messages
    diagnostics_period: 1.0
    # frames in the rate / latency window of the diagnostics
    latency_window: 100
    # QoS of any input or output (rclpy's QoSOverridingOptions: history, depth, reliability; read when
    # created; by the topic's resolved name). Inputs default to sensor data (best effort, keep last 5), outputs
    # to reliable, keep last 10:
    # qos_overrides:
    #   /camera/color/image_raw:
    #     subscription:
    #       reliability: reliable
    #       depth: 10
