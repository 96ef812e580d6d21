"""Persistence: the only package that imports sqlalchemy. ORM models, repositories, the frame store."""
