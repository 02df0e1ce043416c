# 30 light positions spread over the hemisphere (elevations 15-80 degrees).
# Made by: rig positions hemisphere --count 30
settle_s: 0.5
positions:
- {name: p00, azimuth: 0.0, elevation: 15.719}
- {name: p01, azimuth: 137.508, elevation: 17.165}
- {name: p02, azimuth: 275.016, elevation: 18.622}
- {name: p03, azimuth: 52.523, elevation: 20.091}
- {name: p04, azimuth: 190.031, elevation: 21.575}
- {name: p05, azimuth: 327.539, elevation: 23.074}
- {name: p06, azimuth: 105.047, elevation: 24.59}
- {name: p07, azimuth: 242.554, elevation: 26.124}
- {name: p08, azimuth: 20.062, elevation: 27.679}
- {name: p09, azimuth: 157.57, elevation: 29.256}
- {name: p10, azimuth: 295.078, elevation: 30.858}
- {name: p11, azimuth: 72.585, elevation: 32.487}
- {name: p12, azimuth: 210.093, elevation: 34.147}
- {name: p13, azimuth: 347.601, elevation: 35.839}
- {name: p14, azimuth: 125.109, elevation: 37.569}
- {name: p15, azimuth: 262.616, elevation: 39.339}
- {name: p16, azimuth: 40.124, elevation: 41.156}
- {name: p17, azimuth: 177.632, elevation: 43.025}
- {name: p18, azimuth: 315.14, elevation: 44.952}
- {name: p19, azimuth: 92.648, elevation: 46.946}
- {name: p20, azimuth: 230.155, elevation: 49.018}
- {name: p21, azimuth: 7.663, elevation: 51.179}
- {name: p22, azimuth: 145.171, elevation: 53.447}
- {name: p23, azimuth: 282.679, elevation: 55.844}
- {name: p24, azimuth: 60.186, elevation: 58.398}
- {name: p25, azimuth: 197.694, elevation: 61.153}
- {name: p26, azimuth: 335.202, elevation: 64.172}
- {name: p27, azimuth: 112.71, elevation: 67.564}
- {name: p28, azimuth: 250.217, elevation: 71.533}
- {name: p29, azimuth: 27.725, elevation: 76.583}
