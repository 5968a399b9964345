# Hard scenario (issue 13, item 5): the reference cell with a crowded target rack: 90 % of the
# 24 slots hold a vial (reference 50 %): round(0.9 * 24) = 22, so two stay free. The detector
# must find a free slot among occupied ones, and a search that strays one pitch lands on a
# standing vial or in a neighbouring free slot (a wrong slot) instead of an empty rim.
target_rack:
  occupied_fraction: 0.9
