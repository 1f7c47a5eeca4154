"""cloudstudio.segmentation"""
