# langsplat.yaml with SAM's fast GPU settings: the image encoder and the mask decoder in
# bfloat16 and the mask filters on SAM's 256x256 logits. On one H100 the whole 2D stage
# (SAM vit_h + ViT-B-16, 180 images of 1296x840, LangSplat's 1 + 4 crops of 32x32 points)
# took 132.5 s with these settings (bench/results/semantics2d_gpu_h100_s8.json), where
# float32 SAM alone takes ~2.0 s an image. They are not the defaults: the masks may differ
# slightly from float32 SAM's, and that has not been checked with real weights yet.
#   lsvdb embed --settings configs/langsplat_fast_gpu.yaml --ply scene.ply --data DATASET --out RUN
masks:
  generator: sam
  model_type: vit_h
  checkpoint: sam_vit_h_4b8939.pth
  image_encoder_bf16: true
  mask_decoder_bf16: true
  filter_on_low_res: true
  points_per_batch: 1024      # ~19 GiB of GPU memory at 1296x840; 256 on a card under 70 GiB
encoder:
  model_name: ViT-B-16
  pretrained: laion2b_s34b_b88k
  precision: fp16
