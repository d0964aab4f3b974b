# Parameters of stereo_node, with their defaults (`ros2 param describe /stereo_node <name>`
# shows each range). Loaded by launch/stereo_node.launch.py; use it directly with
#   ros2 run acv_ros stereo_node --ros-args --params-file config/stereo_node.yaml
# "/**" applies it whatever the node is named or namespaced.
/**:
  ros__parameters:
    # Start-up only (read-only while running).
    model: acvnet_fast              # acvnet_fast | acvnet
    weights: ''                     # empty: the weights shipped for the model
    device: auto                    # auto | cpu | cuda | cuda:N
    precision: auto                 # auto | fp32 | bf16 | fp16 (fp16: CUDA only)
    backend: torch                  # torch | onnxruntime | openvino | onnxruntime-int8 | openvino-int8 | auto (exports cached)
    threads: 0                      # PyTorch CPU threads; 0 keeps the PyTorch default
    sgbm_fusion: true               # keep SGBM's disparity where the weights' fitted choice says
    image_transport: raw            # raw | compressed (CompressedImage on <image topic>/compressed)
    rectify: false                  # true: raw camera images on left|right/image_raw, rectified here
    approximate_sync: false         # false: left and right stamps must be identical
    approximate_sync_tolerance_seconds: 0.0   # with approximate_sync; 0: closest partner
    queue_size: 5                   # images waiting per side for a partner, 1..100
    use_system_default_qos: false   # false: SensorData (best effort) subscriptions
    diagnostics_period_seconds: 1.0 # /diagnostics period, 0.1..60

    # Changeable at runtime (`ros2 param set`); they apply to the next pair processed.
    max_disparity: 192              # 1..512 input pixels, > min_disparity
    min_disparity: 0                # 0..511; invalid pixels are published as min_disparity - 1
    input_scale: 1.0                # 0.1..2.0; outputs stay at input resolution
    confidence_threshold: 0.0       # 0..1; less confident pixels are published as invalid
    publish_confidence: true
    publish_depth: true
    publish_points: false           # organised PointCloud2 (x y z rgb) on points2
    points_max_depth: 0.0           # metres; farther points are NaN in points2; 0: no limit
