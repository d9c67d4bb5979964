<scene version="3.0.0">
  <integrator type="path">
    <integer name="max_depth" value="4" />
  </integrator>
  <shape type="ply" id="floor">
    <string name="filename" value="floor.ply" />
    <transform name="to_world">
      <matrix value="1 0 0 0 0 0 1 -1.89472133 0 -1 0 0 0 0 0 1" />
    </transform>
    <bsdf type="conductor">
      <rgb name="eta" value="1.4114, 0.252, 1.7318" />
      <rgb name="k" value="3.8155, 2.3952, 2.141" />
    </bsdf>
  </shape>
  <shape type="ply" id="ceiling">
    <string name="filename" value="ceiling.ply" />
    <transform name="to_world">
      <matrix value="1 0 0 0 0 0 -1 1.89472133 0 1 0 0 0 0 0 1" />
    </transform>
    <bsdf type="twosided">
      <bsdf type="roughplastic">
        <string name="distribution" value="ggx" />
        <float name="alpha" value="0.434" />
        <float name="int_ior" value="1.693" />
        <rgb name="diffuse_reflectance" value="0.3563, 0.4783, 0.4186" />
        <boolean name="nonlinear" value="true" />
      </bsdf>
    </bsdf>
  </shape>
  <shape type="ply" id="back">
    <string name="filename" value="back.ply" />
    <transform name="to_world">
      <matrix value="1 0 0 0 0 1 0 0 0 0 1 -1.55891912 0 0 0 1" />
    </transform>
    <bsdf type="plastic">
      <float name="int_ior" value="1.343" />
      <rgb name="diffuse_reflectance" value="0.5819, 0.0794, 0.399" />
      <boolean name="nonlinear" value="false" />
    </bsdf>
  </shape>
  <shape type="ply" id="front">
    <string name="filename" value="front.ply" />
    <transform name="to_world">
      <matrix value="-1 0 0 0 0 1 0 0 0 0 -1 1.55891912 0 0 0 1" />
    </transform>
    <bsdf type="twosided">
      <bsdf type="roughconductor">
        <string name="distribution" value="beckmann" />
        <float name="alpha" value="0.0794" />
        <string name="material" value="W" />
      </bsdf>
    </bsdf>
  </shape>
  <shape type="ply" id="left">
    <string name="filename" value="left.ply" />
    <transform name="to_world">
      <matrix value="0 0 1 -1.38847309 0 1 0 0 -1 0 0 0 0 0 0 1" />
    </transform>
    <bsdf type="plastic">
      <float name="int_ior" value="1.729" />
      <rgb name="diffuse_reflectance" value="0.7657, 0.7044, 0.8931" />
      <boolean name="nonlinear" value="true" />
    </bsdf>
  </shape>
  <shape type="ply" id="right">
    <string name="filename" value="right.ply" />
    <transform name="to_world">
      <matrix value="0 0 -1 1.38847309 0 1 0 0 1 0 0 0 0 0 0 1" />
    </transform>
    <bsdf type="roughplastic">
      <string name="distribution" value="beckmann" />
      <float name="alpha" value="0.064" />
      <float name="int_ior" value="1.382" />
      <rgb name="diffuse_reflectance" value="0.3044, 0.8761, 0.3513" />
      <boolean name="nonlinear" value="false" />
    </bsdf>
  </shape>
  <shape type="ply" id="object0_icosphere">
    <string name="filename" value="object0_icosphere.ply" />
    <transform name="to_world">
      <matrix value="0.351611737 -0.433663101 -0.0673004899 -0.261471717 0.296273499 0.173081763 0.536386491 -0.813654172 -0.334922416 -0.302163999 0.4038352 -0.439110434 0 0 0 1" />
    </transform>
    <bsdf type="twosided">
      <bsdf type="roughplastic">
        <string name="distribution" value="beckmann" />
        <float name="alpha" value="0.0533" />
        <float name="int_ior" value="1.721" />
        <rgb name="diffuse_reflectance" value="0.281, 0.4449, 0.8437" />
        <boolean name="nonlinear" value="false" />
      </bsdf>
    </bsdf>
  </shape>
  <shape type="ply" id="object1_hull">
    <string name="filename" value="object1_hull.ply" />
    <transform name="to_world">
      <matrix value="0.167420305 0.199705634 0.194573597 0.67923997 -0.348591737 -0.00708986613 0.183561821 -1.03634845 0.173299353 -0.207192043 0.181261859 0.502797151 0 0 0 1" />
    </transform>
    <bsdf type="diffuse">
      <rgb name="reflectance" value="0.8769, 0.6133, 0.5566" />
    </bsdf>
  </shape>
  <shape type="ply" id="object2_box">
    <string name="filename" value="object2_box.ply" />
    <transform name="to_world">
      <matrix value="-0.248814666 -0.427904235 0.391862908 0.591963591 0.414340249 -0.515211485 -0.139996803 -0.442104376 0.417307543 0.25641522 0.372644951 -0.417808675 0 0 0 1" />
    </transform>
    <boolean name="face_normals" value="true" />
    <bsdf type="roughconductor">
      <string name="distribution" value="beckmann" />
      <float name="alpha" value="0.2935" />
      <string name="material" value="Al" />
    </bsdf>
  </shape>
  <shape type="ply" id="object3_box">
    <string name="filename" value="object3_box.ply" />
    <transform name="to_world">
      <matrix value="-0.0412465885 0.221100495 0.335220475 0.426973393 0.278032521 -0.0833724651 0.106447926 -1.26925735 0.0883570031 0.365561265 -0.178472374 -0.548183035 0 0 0 1" />
    </transform>
    <bsdf type="twosided">
      <bsdf type="conductor">
        <string name="material" value="Au" />
      </bsdf>
    </bsdf>
  </shape>
  <shape type="ply" id="light0">
    <string name="filename" value="light0.ply" />
    <transform name="to_world">
      <matrix value="0.98732323 -0.124409446 -0.0985653598 -0.637225738 -0.0985344733 0.00641664801 -0.99511295 1.85682691 0.12443391 0.992210218 -0.00592331362 -1.01818664 0 0 0 1" />
    </transform>
    <bsdf type="diffuse">
      <float name="reflectance" value="0" />
    </bsdf>
    <emitter type="area">
      <rgb name="radiance" value="374.4398, 347.30767, 133.25025" />
    </emitter>
  </shape>
  <shape type="ply" id="light1">
    <string name="filename" value="light1.ply" />
    <transform name="to_world">
      <matrix value="0.966470733 -0.0522941726 -0.25139539 0.951251049 -0.23563583 0.208398271 -0.949234384 1.85682691 0.102029791 0.976645012 0.189088449 0.274135323 0 0 0 1" />
    </transform>
    <bsdf type="diffuse">
      <float name="reflectance" value="0" />
    </bsdf>
    <emitter type="area">
      <rgb name="radiance" value="49.41115, 62.00008, 3.58799" />
    </emitter>
  </shape>
  <shape type="ply" id="light2">
    <string name="filename" value="light2.ply" />
    <transform name="to_world">
      <matrix value="0.95327021 -0.24395365 -0.178220435 -0.170218662 -0.252095691 -0.317184857 -0.914243693 1.85682691 0.166504262 0.916449881 -0.363862539 -0.353957056 0 0 0 1" />
    </transform>
    <bsdf type="diffuse">
      <float name="reflectance" value="0" />
    </bsdf>
    <emitter type="area">
      <rgb name="radiance" value="2.8728, 4.93252, 9.4623" />
    </emitter>
  </shape>
  <shape type="ply" id="light3">
    <string name="filename" value="light3.ply" />
    <transform name="to_world">
      <matrix value="0.989163462 0.0299259805 -0.143736154 -0.0154765926 -0.145235132 0.342835586 -0.928100489 1.85682691 0.0215035513 0.938918632 0.343466738 -0.24155583 0 0 0 1" />
    </transform>
    <bsdf type="diffuse">
      <float name="reflectance" value="0" />
    </bsdf>
    <emitter type="area">
      <rgb name="radiance" value="57.03853, 5.71203, 19.07747" />
    </emitter>
  </shape>
  <sensor type="perspective">
    <float name="fov" value="41.982" />
    <string name="fov_axis" value="x" />
    <transform name="to_world">
      <matrix value="-0.858047153 0.349628677 0.376184624 -0.627639346 0 0.73248818 -0.680779748 -0.246057224 -0.513570914 -0.584141125 -0.628509398 0.958356353 0 0 0 1" />
    </transform>
    <sampler type="independent">
      <integer name="sample_count" value="16" />
    </sampler>
    <film type="hdrfilm">
      <integer name="width" value="16" />
      <integer name="height" value="16" />
      <string name="pixel_format" value="rgb" />
      <rfilter type="box" />
    </film>
  </sensor>
</scene>
