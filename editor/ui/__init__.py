"""cloudstudio.editor.ui"""
