<?xml version="1.0" encoding="UTF-8"?>
<!-- crossroad: every edge 2 lanes x 0.5 m, speed limit 1 m/s, passenger only.
     Arms: two-way roads X_in (X->C) and X_out (C->X), spreadType="right" so the two directions sit side by side (4 lanes, 2 m).
     Ring: 4 one-way clockwise quarter circles, centre (0,0), road centre-line radius 6 m, spreadType="center", sampled every 5 deg.
     Priorities: ring 3 > N-S arms 2 > E-W arms 1 (ring traffic has way at the arm ends; N-S is the main road at C). -->
<edges>
    <edge id="N_in" from="N" to="C" priority="2" numLanes="2" width="0.5" speed="1.0" allow="passenger" spreadType="right"/>
    <edge id="N_out" from="C" to="N" priority="2" numLanes="2" width="0.5" speed="1.0" allow="passenger" spreadType="right"/>
    <edge id="E_in" from="E" to="C" priority="1" numLanes="2" width="0.5" speed="1.0" allow="passenger" spreadType="right"/>
    <edge id="E_out" from="C" to="E" priority="1" numLanes="2" width="0.5" speed="1.0" allow="passenger" spreadType="right"/>
    <edge id="S_in" from="S" to="C" priority="2" numLanes="2" width="0.5" speed="1.0" allow="passenger" spreadType="right"/>
    <edge id="S_out" from="C" to="S" priority="2" numLanes="2" width="0.5" speed="1.0" allow="passenger" spreadType="right"/>
    <edge id="W_in" from="W" to="C" priority="1" numLanes="2" width="0.5" speed="1.0" allow="passenger" spreadType="right"/>
    <edge id="W_out" from="C" to="W" priority="1" numLanes="2" width="0.5" speed="1.0" allow="passenger" spreadType="right"/>
    <edge id="ring_NE" from="N" to="E" priority="3" numLanes="2" width="0.5" speed="1.0" allow="passenger" spreadType="center" shape="0,6 0.5229,5.9772 1.0419,5.9088 1.5529,5.7956 2.0521,5.6382 2.5357,5.4378 3,5.1962 3.4415,4.9149 3.8567,4.5963 4.2426,4.2426 4.5963,3.8567 4.9149,3.4415 5.1962,3 5.4378,2.5357 5.6382,2.0521 5.7956,1.5529 5.9088,1.0419 5.9772,0.5229 6,0"/>
    <edge id="ring_ES" from="E" to="S" priority="3" numLanes="2" width="0.5" speed="1.0" allow="passenger" spreadType="center" shape="6,0 5.9772,-0.5229 5.9088,-1.0419 5.7956,-1.5529 5.6382,-2.0521 5.4378,-2.5357 5.1962,-3 4.9149,-3.4415 4.5963,-3.8567 4.2426,-4.2426 3.8567,-4.5963 3.4415,-4.9149 3,-5.1962 2.5357,-5.4378 2.0521,-5.6382 1.5529,-5.7956 1.0419,-5.9088 0.5229,-5.9772 0,-6"/>
    <edge id="ring_SW" from="S" to="W" priority="3" numLanes="2" width="0.5" speed="1.0" allow="passenger" spreadType="center" shape="0,-6 -0.5229,-5.9772 -1.0419,-5.9088 -1.5529,-5.7956 -2.0521,-5.6382 -2.5357,-5.4378 -3,-5.1962 -3.4415,-4.9149 -3.8567,-4.5963 -4.2426,-4.2426 -4.5963,-3.8567 -4.9149,-3.4415 -5.1962,-3 -5.4378,-2.5357 -5.6382,-2.0521 -5.7956,-1.5529 -5.9088,-1.0419 -5.9772,-0.5229 -6,0"/>
    <edge id="ring_WN" from="W" to="N" priority="3" numLanes="2" width="0.5" speed="1.0" allow="passenger" spreadType="center" shape="-6,0 -5.9772,0.5229 -5.9088,1.0419 -5.7956,1.5529 -5.6382,2.0521 -5.4378,2.5357 -5.1962,3 -4.9149,3.4415 -4.5963,3.8567 -4.2426,4.2426 -3.8567,4.5963 -3.4415,4.9149 -3,5.1962 -2.5357,5.4378 -2.0521,5.6382 -1.5529,5.7956 -1.0419,5.9088 -0.5229,5.9772 0,6"/>
</edges>
