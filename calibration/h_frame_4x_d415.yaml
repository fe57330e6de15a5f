# Reference rig: four D415s on an H-shaped frame (two upper, two lower), aimed at a shared
# capture volume about 2.6 m in front of the frame.
# Rig frame: origin on the floor below the frame's centre, x right, y forward (into the scene),
# z up; metres. T_rig_camera maps camera coordinates (x right, y down, z forward) to the rig.
# Depth intrinsics are the factory calibration of four real D415 units at 1280x720
# (from VCL3D/DeepDepthDenoising assets, MIT, (c) 2019 Visual Computing Lab, CERTH).
rig: h_frame
cameras:
  cam0:
    unit: M72f
    factory_serial: "805212060269"
    firmware: "05.11.01.00"
    intrinsics: {width: 1280, height: 720, fx: 943.5726, fy: 943.5726, cx: 636.6030, cy: 352.9541}
    T_rig_camera:
      - [ 0.974391160661, -0.071865016751,  0.213066387291, -0.600000000000]
      - [-0.224859658512, -0.311414699722,  0.923287072784,  0.000000000000]
      - [-0.000000035932, -0.947552797560, -0.319599273835,  1.900000000000]
      - [ 0.000000000000,  0.000000000000,  0.000000000000,  1.000000000000]
  cam1:
    unit: M72e
    factory_serial: "751412060255"
    firmware: "05.11.01.00"
    intrinsics: {width: 1280, height: 720, fx: 939.2351, fy: 939.2351, cx: 639.2382, cy: 350.4109}
    T_rig_camera:
      - [ 0.974391160661,  0.071865016751, -0.213066387291,  0.600000000000]
      - [ 0.224859658512, -0.311414699722,  0.923287072784,  0.000000000000]
      - [ 0.000000035932, -0.947552797560, -0.319599273835,  1.900000000000]
      - [ 0.000000000000,  0.000000000000,  0.000000000000,  1.000000000000]
  cam2:
    unit: M72g
    factory_serial: "747612061027"
    firmware: "05.11.01.00"
    intrinsics: {width: 1280, height: 720, fx: 960.0206, fy: 960.0206, cx: 653.7922, cy: 360.2734}
    T_rig_camera:
      - [ 0.974391107817,  0.025122849469,  0.223452033872, -0.600000000000]
      - [-0.224859887501,  0.108864884020,  0.968290487416,  0.000000000000]
      - [ 0.000000136406, -0.993739039920,  0.111726096048,  0.700000000000]
      - [ 0.000000000000,  0.000000000000,  0.000000000000,  1.000000000000]
  cam3:
    unit: M72i
    factory_serial: "802212060229"
    firmware: "05.11.01.00"
    intrinsics: {width: 1280, height: 720, fx: 938.2324, fy: 938.2324, cx: 655.3881, cy: 365.6691}
    T_rig_camera:
      - [ 0.974391107817, -0.025122849469, -0.223452033872,  0.600000000000]
      - [ 0.224859887501,  0.108864884020,  0.968290487416,  0.000000000000]
      - [-0.000000136406, -0.993739039920,  0.111726096048,  0.700000000000]
      - [ 0.000000000000,  0.000000000000,  0.000000000000,  1.000000000000]
