"""Training of the DPU-ready YOLOv8-seg on the synthetic lunar scenes (torch only).

- ``outputs.raw_outputs(model, images)``: the head's pre-decode outputs (box-distribution
  logits, class logits, mask coefficients, prototypes) of a ``lsc.models.yolov8_seg`` model.
- ``assigner.TaskAlignedAssigner``: TOOD / YOLOv8 label assignment.
- ``loss.SegLoss``: the YOLOv8 segmentation loss (CIoU + DFL + BCE class + prototype mask BCE).
- ``data``: on-the-fly lunar scenes by seed range, the on-disk YOLO-seg folders
  ``lsc.data.lunar.write_dataset`` writes, seeded augmentation, collation.
- ``init_onnx.state_dict_from_onnx(path, model)``: an exported ONNX's initializers as the
  model's state dict (warm start across activations, ``--init-onnx``).
- ``train.train(cfg) -> Path``: the training loop (EMA, warmup + cosine LR, periodic mask
  mAP validation, checkpoint / resume, CSV + markdown log, ONNX export of the best EMA).

Importing ``lsc.models`` does not import this package (nor torch).
"""
