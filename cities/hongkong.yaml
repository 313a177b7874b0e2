# Hong Kong: UrbanNav (HDL-32E, Xsens, ZED2, NovAtel SPAN-CPT) against the Lands Department
# 2020 airborne LiDAR survey (0.25 m spacing), HK1980 Grid.
# The bags are the UrbanNav-HK releases; put them under bags/ (or change the paths).
# The ALS is distributed by the Lands Department in map-sheet tiles; tile_index is the GeoJSON
# index of those sheets (docs/tile-index.md says how to write one from the sheet list).
name: hongkong
crs: "EPSG:2326"          # Hong Kong 1980 Grid System, metres
enu_origin: {lat: 22.3000, lon: 114.1710, h: 0.0}   # Tsim Sha Tsui
als:
  tile_index: als/hk_lands_department_2020_index.geojson
  buffer_m: 100.0
  point_spacing_m: 0.25
  allowed_schemes: [https, s3, file]
sensors:
  profile: urbannav
sequences:
  - {name: medium, bag: bags/UrbanNav-HK-Medium-Urban-1.bag, span_file: bags/UrbanNav_whampoa_raw_span.txt, split: train}
  - {name: deep, bag: bags/UrbanNav-HK-Deep-Urban-1.bag, span_file: bags/UrbanNav_TST_GT_raw.txt, split: eval}
  - {name: harsh, bag: bags/UrbanNav-HK-Harsh-Urban-1.bag, span_file: bags/UrbanNav_harsh_raw_span.txt, split: train}
release:
  version: 0.1.0
  output_root: releases
