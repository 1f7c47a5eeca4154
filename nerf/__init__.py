"""cloudstudio.nerf"""
