# Parameters of rgbd_pose's pose_node, every one at its default (docs/node.md, "Parameters", has
# types and ranges). Generated from pose_node/params.py by scripts/generate_params.py: edit the
# table there, not this file.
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
    # CPU threads for torch; 0 = one fewer than the CPU cores (at least 1), so that the executor's callbacks and the middleware keep a core (docs/benchmarks.md) (read at configure)
    torch_threads: 0
    # configure: one detection of a made-up frame, so that the first frame does not pay the first calls' one-time costs (~0.9 s on 2 CPU cores); the background detector's process does the same (read at configure)
    warm_up: true
    # network precision: fp32, or bf16 / fp16 autocast (fp16: CUDA only); voting, ICP and poses stay fp32 (read at configure)
    precision: "fp32"
    # run the networks' convolutions in NHWC layout (read at configure)
    channels_last: false
    # torch.compile mode of the networks (reduce-overhead = CUDA graphs); the first frames of each batch size compile (read at configure)
    compile: "none"
    # comma-separated object names to publish; empty = every object of the checkpoint (read at configure)
    objects: ""
    # colour image (sensor_msgs/Image); relative names resolve in the node's namespace (depth_image_proc's names) (read at configure)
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
    # publish a pose only when its segmented region's score (the mean probability of its class over the mask) is at least this; external masks score 1 (docs/node.md); -1: the checkpoint's choice (its publish.json), else 0.6
    min_seg_score: -1.0
    # publish a pose only when its confidence (the probability that it is right, from how the posed model fits the depth and the mask: the checkpoint's confidence.json, model/inference/confidence.py) is at least this; 0 = off, and a checkpoint without confidence.json needs 0; -1: the checkpoint's choice (its publish.json), else 0.5
    min_confidence: -1.0
    # diagnostics: WARN for a published object whose sigma is above this
    warn_sigma: 0.15
    # diagnostics: WARN for a published object whose inlier ratio is below this
    warn_inlier_ratio: 0.5
    # skip instances with fewer mask pixels of valid depth
    min_points: 30
    # drop segmented regions smaller than this [px]
    min_area: 100
    # a class is an object of its segmented region when its pixels' mean probability reaches this; unsure patches join their neighbour (0 = every class is an object)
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
    icp_mode: "plane"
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
    # verification: add this x refine_trunc x the fraction of model points a hypothesis puts more than support_tol under the support plane (the depth's dominant plane), for an instance standing on it: nothing goes through the table (docs/refine.md); 0 = off
    support_weight: 1.0
    # support test: a model point counts when it lies more than this under the support plane [m]
    support_tol: 0.01
    # ICP / fit: observed points farther than this from the model are ignored [m]
    refine_trunc: 0.02
    # reject larger images (width x height) as they arrive, before they are queued or decoded (docs/node.md, "Bounded cost per frame")
    max_image_pixels: 16777216
    # depth farther than this [m], and nearer than 1 mm, negative or not finite, is invalid (0) in every stage, the frames with such measured depth counted as frames_depth_out_of_range
    max_depth_m: 10.0
    # refuse a depth image as it arrives when fewer than this fraction of its pixels (and fewer than min_points) hold valid depth (no_valid_depth): nothing to estimate on, and what random or byte-swapped data looks like (1-3% valid); 0 = min_points alone
    min_valid_depth_fraction: 0.1
    # larger frames are scaled down to this many pixels after decoding (colour area-averaged, depth nearest, K scaled), and the segmentation network's input is at most this large: the time and memory of a frame have a ceiling whatever the camera sends
    max_working_pixels: 1228800
    # drop a synchronised frame whose header stamp is older than this by the node's clock when the worker takes it, counted as frames_too_old; needs the camera's clock in step with the node's (or use_sim_time); 0 = off
    max_age_ms: 1000.0
    # /diagnostics: WARN "no input", naming the silent topics, when no synchronised frame arrived for this long while active; object statuses then stop repeating the last frame
    stale_after_s: 2.0
    # track: after a detection, follow the published instances on each new frame by ICP from their last poses (no networks; the whole pipeline again when a track is lost, on ~/reset and every redetect_period_s); detect: the whole pipeline on every frame
    mode: "track"
    # mode track: detect again this long [s] after the last detection (by the frames' stamps, from the first frame after it, or after its result merged), to find objects that came into view and to correct the tracks
    redetect_period_s: 2.0
    # mode track: when the last detection left an instance of a published object unpublished (below the thresholds: no track follows it), detect again this long [s] after it instead of redetect_period_s (the still gate applies as to redetect_period_s, but for redetect_unpublished_tries); redetect_period_s or more: every redetect_period_s
    redetect_unpublished_period_s: 0.5
    # mode track: while detections leave an instance unpublished, this many of them in a row come after redetect_unpublished_period_s even on a still view (each image's noise differs, and a later one may pose it); after them the still gate applies (redetect_still_period_s); 0: to every one
    redetect_unpublished_tries: 3
    # mode track: while nothing changed since the period began (every held track within 1 cm and 15 deg of where it was, the depth outside their boxes within 2 cm + 1 cm per metre), a re-detection waits this long [s] instead of redetect_period_s; redetect_period_s or less: every redetect_period_s (docs/tracking.md)
    redetect_still_period_s: 10.0
    # mode track: a re-detection poses only the instances that no held track explains (its object, boxes overlapping by IoU >= 0.5); the tracks it explains go on as they are. false: every instance posed again, each track kept or corrected by its detection (docs/tracking.md)
    redetect_untracked_only: true
    # mode track: re-detections run beside the tracks (detector_process), so the frame path does not wait for them; a finished one is merged into the tracks on a later frame; false: on the frame path, which drops the frames that arrive meanwhile (docs/tracking.md)
    background_detection: false
    # background_detection: the detector runs in a child process (its own interpreter, which holds no lock the tracks need, and a second copy of the networks in memory); false: on a thread of the node's process
    detector_process: true
    # mode track: ICP steps per tracked instance and frame
    track_icp_iters: 3
    # mode track: a track is lost when its depth points lie farther than this from the posed model's surface, on average [m]
    track_max_residual: 0.006
    # mode track: ICP pairs an observed point with a model point only where the depth's surface normal there turns less than this from the model's [deg] (the floor beside a flat object does not pull it along the floor); 0: every pair within the gate
    track_normal_gate_deg: 30.0
    # mode track: a track is lost when the posed model explains less than this fraction of the depth points around it
    track_min_inlier_fraction: 0.6
    # poses per instance in ~/detections: the kept one, then the next-best verified ones (other anchors and twins) that turn at least 20 degrees from each kept one and are no symmetry of it, each scored by its confidence; for a planner's second try when the first pose is ambiguous
    hypotheses_per_detection: 1
    # detection: regions of the depth above the support plane, split at depth jumps, that no segmentation instance covers join its instances as proposals (what it missed, or cut up and mislabelled), and detections of one object are kept once; needs a confidence fitted for them (rgbd-pose calibrate --param depth_proposals=true) and its own publish thresholds; off: on held-out splits it gains under strong shift, loses a little under mild shift and costs 1.2-1.6x a detection (docs/robustness.md, "Depth proposals")
    depth_proposals: false
    # detection, with depth_proposals: such a region is posed as each of its this many most probable objects (a quick verification each) and the surest pose kept, scored by how sure the segmentation is that an object is there; 1: only its most probable object, when at least seg_min_conf
    depth_proposal_classes: 4
    # detection, with depth_proposal_classes > 1: pose such a region only when the segmentation thinks it at least this likely an object (1 - its mean background probability; a distractor or the floor costs no estimate); a pose under min_seg_score is not published anyway
    depth_proposal_min_objectness: 0.5
    # detection: a segmentation instance scored under instance_classes_below is posed as the object it names and as its next most probable ones, this many in all (by mean probability over its mask, which scores each; a quick verification each), and the surest pose kept; 1: only the object it names
    instance_classes: 1
    # detection, with instance_classes > 1: only instances whose segmentation score is under this are posed as their other probable objects too (1: every instance)
    instance_classes_below: 1.0
    # instance ids: a published instance continues the last frames' instance of its object whose centre is within this many object diameters; ~/<object>/pose follows one id while it is published
    id_gate: 0.5
    # instance ids: an instance missing from the processed frames for longer than this [s] is forgotten (it comes back with a new id); a gap between two processed frames does not count
    id_grace_s: 1.0
    # on demand: process only the frames that ~/estimate (std_srvs/Trigger) calls ask for, the next synchronised one after each call; false = every frame, and a call answers with the next one
    trigger_mode: false
    # how long an ~/estimate call waits for the next synchronised frame to be processed
    trigger_timeout_s: 5.0
    # broadcast each published instance on /tf: parent = the image's optical frame, child = <tf_prefix><object>_<instance id> (read at configure)
    publish_tf: false
    # the /tf child frames' prefix (letters, digits, _ and /, not starting with /) (read at configure)
    tf_prefix: "rgbd_pose/"
    # publish ~/markers (MarkerArray of the meshes at their poses)
    publish_markers: false
    # publish ~/debug_image (projected model points and axes)
    publish_debug: false
    # seconds between /diagnostics messages
    diagnostics_period: 1.0
    # frames in the rate / latency window of the diagnostics
    latency_window: 100
