"""The paper's model, one file per component, each importing only the files below it:

    common          small blocks (MLP, LayerNorm2d)
    geometry        SE(3), projection and lifting (Eq. 2), voxelization
    sparse          sparse tensor and sparse 3D convolution in plain PyTorch
    image_encoder   hierarchical image encoder + FPN neck (strides 4, 8, 16)
    lidar_encoder   MinkUNet-style encoder/decoder on sparse voxels
    umpe            Unified Multi-modal Positional Encoding (Sec. 4.3, Eq. 1-5)
    frame           a frame's inputs, encoded features and one step's output
    prompts         typed prompt containers
    prompt_encoder  clicks, boxes and masks -> prompt tokens and dense embeddings
    mask_decoder    one two-way transformer over both modalities (Sec. 4.2)
    memory          memory encoder, object pointers, memory bank (Sec. 4.2)
    mcma            Motion-aware Cross-modal Memory Attention (Sec. 4.4, Eq. 6-9)
    model           SAM4DLite: one tracking step of one frame

Nothing here imports from above the package (no predictor, training or OpenCV).
"""
