classes:
- name: wall
  color:
  - 174
  - 199
  - 232
- name: floor
  color:
  - 152
  - 223
  - 138
- name: ceiling
  color:
  - 120
  - 110
  - 200
- name: table
  color:
  - 255
  - 152
  - 150
- name: chair
  color:
  - 188
  - 189
  - 34
- name: sofa
  color:
  - 140
  - 86
  - 75
- name: cabinet
  color:
  - 31
  - 119
  - 180
- name: box
  color:
  - 255
  - 187
  - 120
- name: lamp
  color:
  - 247
  - 182
  - 210
- name: picture
  color:
  - 148
  - 103
  - 189
- name: door
  color:
  - 214
  - 39
  - 40
