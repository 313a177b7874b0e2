# San Francisco: UrbanLoco (RoboSense 32, six compressed cameras, u-blox, SPAN-CPT) against the
# USGS 3DEP "CA San Francisco B23" lidar (2023, 0.15 m spacing), NAD83(2011) / UTM zone 10N.
name: sanfrancisco
crs: "EPSG:6339"          # NAD83(2011) / UTM zone 10N, metres (heights NAVD88 in the tiles)
enu_origin: {lat: 37.7937, lon: -122.3965, h: 0.0}  # Market Street / Embarcadero
als:
  tile_index: als/usgs_ca_sanfrancisco_b23_index.geojson
  buffer_m: 100.0
  point_spacing_m: 0.15
  allowed_schemes: [https, s3, file]
sensors:
  profile: urbanloco
  camera: {downscale: 0.25}
sequences:
  - {name: "3350", bag: bags/CA-20190828153350_blur_align.bag, split: train}
  - {name: "0248", bag: bags/CA-20190828190248_blur_align.bag, split: train}
  - {name: "0411", bag: bags/CA-20190828190411_blur_align.bag, split: eval}
  - {name: "4706", bag: bags/CA-20190828184706_blur_align.bag, split: eval}
  - {name: "5828", bag: bags/CA-20190828155828_blur_align.bag, split: train}
  - {name: "1211", bag: bags/CA-20190828171211_blur_align.bag, split: train}
  - {name: "1451", bag: bags/CA-20190828161451_blur_align.bag, split: train}
release:
  version: 0.1.0
  output_root: releases
