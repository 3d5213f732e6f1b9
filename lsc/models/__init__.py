"""Torch model definitions (YOLOv8-seg, MobileNetV3) and their deterministic ONNX export.

Importing this package imports torch; the compiler core never does. Use
``lsc.models.export.export_yolov8_seg`` / ``export_mobilenetv3`` to write test ONNX files.
"""
