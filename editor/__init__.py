"""cloudstudio.editor"""
