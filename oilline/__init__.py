"""oilline: the line as the whole product knows it, the ground floor that imports nothing of the project.

Its configuration (:mod:`oilline.config`), its signals and tag table with their Modbus codec
(:mod:`oilline.signals`, :mod:`oilline.tags`, :mod:`oilline.tagcodec`), the scenarios that script what
happens on it (:mod:`oilline.scenarios`) and its steady and lumped hydraulics (:mod:`oilline.hydraulics`).
The controller, the plant and the applications stand on it (docs/architecture.md).
"""
