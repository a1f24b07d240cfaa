format_version: 1
object_id: cabinet-017
category: cabinet
instance: alex
dictionary: DICT_4X4_50
links:
- name: base
  markers:
  - id: 3
    side_m: 0.05
  - id: 4
    side_m: 0.05
- name: door
  markers:
  - id: 7
    side_m: 0.05
