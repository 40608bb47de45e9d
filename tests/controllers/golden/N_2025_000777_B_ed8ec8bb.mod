MODULE N_2025_000777_B_ed8ec8bb
  ! posetrail corrected program: targets in {W}, the robot base frame
  ! part_id: "SN-2025-000777/\"B\""  part_seq: 4  job_id: "JOB-7"  fixture_id: "FX-02"
  ! program_id: "PRG-GOLDEN"  nominal: logged program
  ! status: ok
  ! source_log: "/data/cell-3/shift-2025-12-06.mcap"
  ! source_sha256: abababababababababababababababababababababababababababababababab
  ! method: lsq6  n_points: 4  calibration: fixture
  ! offset (p_O = R p_M + t, R = Rz(C) Rx(A) Ry(B)): A_deg=0.25 C_deg=-1.125 B_deg=0.0625 px_mm=1.5 py_mm=-0.75 pz_mm=0.125
  ! sigma: A_deg=0.001 C_deg=0.002 B_deg=0.003 px_mm=0.004 py_mm=0.005 pz_mm=null
  ! fit_rms_mm=0.0031 fit_max_mm=0.0052
  ! posetrail_version: 0.1.0  config_hash: 0123456789abcdef
  LOCAL CONST speeddata pt_v500 := [500.000000000,500,5000,1000];
  LOCAL CONST speeddata pt_v50 := [50.000000000,500,5000,1000];
  LOCAL CONST speeddata pt_v120 := [120.000000000,500,5000,1000];
  LOCAL CONST speeddata pt_v110_5 := [110.500000000,500,5000,1000];
  LOCAL CONST speeddata pt_v300 := [300.000000000,500,5000,1000];
  LOCAL CONST robtarget p0 := [[900.0000000000,-250.5000000000,170.0000000000],[0.000000000000,1.000000000000,0.000000000000,0.000000000000],[1,0,-2,0],[0.0000000000,9E9,9E9,9E9,9E9,9E9]];
  LOCAL CONST robtarget p1 := [[912.3456789010,-247.2500000000,169.9990000000],[0.000000000000,1.000000000000,0.000000000000,0.000000000000],[0,-1,0,1],[1.0000000000,9E9,9E9,9E9,9E9,9E9]];
  LOCAL CONST robtarget p2 := [[924.6913578020,-244.0000000000,169.9980000000],[0.005822001287,0.993702731197,0.108598348663,0.026970075663],[1,0,-2,0],[2.0000000000,9E9,9E9,9E9,9E9,9E9]];
  LOCAL CONST robtarget p3 := [[937.0370367030,-240.7500000000,169.9970000000],[0.696364820173,-0.122787592920,0.696363660466,0.122788015018],[0,-1,0,1],[3.0000000000,9E9,9E9,9E9,9E9,9E9]];
  LOCAL CONST robtarget p4 := [[949.3827156040,-237.5000000000,169.9960000000],[0.653281482438,-0.270598050073,0.653281482438,0.270598050073],[1,0,-2,0],[4.0000000000,9E9,9E9,9E9,9E9,9E9]];
  LOCAL CONST robtarget p5 := [[961.7283945050,-234.2500000000,169.9950000000],[0.061628416716,-0.704416026403,-0.061628416716,-0.704416026403],[0,-1,0,1],[5.0000000000,9E9,9E9,9E9,9E9,9E9]];
  LOCAL CONST robtarget p6 := [[974.0740734060,-231.0000000000,169.9940000000],[0.000871139768,-0.999997716700,-0.000871139768,0.001746088579],[1,0,-2,0],[6.0000000000,9E9,9E9,9E9,9E9,9E9]];
  LOCAL CONST robtarget p7 := [[986.4197523070,-227.7500000000,169.9930000000],[0.000000000000,1.000000000000,0.000000000000,0.000000000000],[0,-1,0,1],[7.0000000000,9E9,9E9,9E9,9E9,9E9]];
  PROC run_N_2025_000777_B_ed8ec8bb()
    ! posetrail: program_id="PRG-GOLDEN"
    MoveJ p0, pt_v500, fine, tool0\WObj:=wobj0; ! posetrail: laser_power_w=0.0
    MoveL p1, pt_v50, fine, tool0\WObj:=wobj0; ! posetrail: laser_power_w=0.0
    MoveL p2, pt_v120, fine, tool0\WObj:=wobj0; ! posetrail: laser_power_w=2200.0
    MoveC p3, p4, pt_v110_5, fine, tool0\WObj:=wobj0; ! posetrail: via_speed_mm_s=120.0 via_laser_power_w=2200.0 laser_power_w=2100.0
    MoveL p5, pt_v120, fine, tool0\WObj:=wobj0; ! posetrail: laser_power_w=2200.0
    MoveL p6, pt_v120, fine, tool0\WObj:=wobj0; ! posetrail: motion="circ" laser_power_w=2200.0
    MoveL p7, pt_v300, fine, tool0\WObj:=wobj0; ! posetrail: laser_power_w=0.0
  ENDPROC
ENDMODULE
