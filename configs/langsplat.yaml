# LangSplat's 2D stage as the paper ran it: SAM vit_h automatic masks with its preprocessing
# settings (one level), ViT-B-16 / laion2b_s34b_b88k on the masked object over white.
# These are the defaults of `lsvdb embed`, written out; float32 SAM, fp16 CLIP on a GPU.
#   lsvdb embed --settings configs/langsplat.yaml --ply scene.ply --data DATASET --out RUN
# Get the SAM checkpoint from https://github.com/facebookresearch/segment-anything#model-checkpoints
# and put it beside this command (or give its path here or with --sam-checkpoint).
masks:
  generator: sam
  model_type: vit_h
  checkpoint: sam_vit_h_4b8939.pth
  levels: [default]
  points_per_side: 32
  pred_iou_thresh: 0.7
  stability_score_thresh: 0.85
  crop_n_layers: 1
  min_mask_region_area: 100
encoder:
  model_name: ViT-B-16
  pretrained: laion2b_s34b_b88k   # open_clip fetches it once; offline, give the checkpoint file's path
  crop: masked
contributors_k: 8
min_labelled_share: 0.5
