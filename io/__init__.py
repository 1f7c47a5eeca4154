"""cloudstudio.io"""
