"""cloudstudio.bench"""
