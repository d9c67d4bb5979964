<scene version="3.0.0">
  <integrator type="path">
    <integer name="max_depth" value="3" />
  </integrator>
  <shape type="ply" id="floor">
    <string name="filename" value="floor.ply" />
    <transform name="to_world">
      <matrix value="1 0 0 0 0 0 1 -1.09799041 0 -1 0 0 0 0 0 1" />
    </transform>
    <bsdf type="twosided">
      <bsdf type="diffuse">
        <rgb name="reflectance" value="0.8814, 0.6042, 0.53" />
      </bsdf>
    </bsdf>
  </shape>
  <shape type="ply" id="ceiling">
    <string name="filename" value="ceiling.ply" />
    <transform name="to_world">
      <matrix value="1 0 0 0 0 0 -1 1.09799041 0 1 0 0 0 0 0 1" />
    </transform>
    <bsdf type="twosided">
      <bsdf type="roughplastic">
        <string name="distribution" value="ggx" />
        <float name="alpha" value="0.1105" />
        <float name="int_ior" value="1.606" />
        <rgb name="diffuse_reflectance" value="0.8531, 0.2769, 0.3542" />
        <boolean name="nonlinear" value="true" />
      </bsdf>
    </bsdf>
  </shape>
  <shape type="ply" id="back">
    <string name="filename" value="back.ply" />
    <transform name="to_world">
      <matrix value="1 0 0 0 0 1 0 0 0 0 1 -1.07766518 0 0 0 1" />
    </transform>
    <bsdf type="twosided">
      <bsdf type="roughconductor">
        <string name="distribution" value="ggx" />
        <float name="alpha" value="0.1231" />
        <string name="material" value="Al" />
      </bsdf>
    </bsdf>
  </shape>
  <shape type="ply" id="front">
    <string name="filename" value="front.ply" />
    <transform name="to_world">
      <matrix value="-1 0 0 0 0 1 0 0 0 0 -1 1.07766518 0 0 0 1" />
    </transform>
    <bsdf type="diffuse">
      <rgb name="reflectance" value="0.5994, 0.6495, 0.5882" />
    </bsdf>
  </shape>
  <shape type="ply" id="left">
    <string name="filename" value="left.ply" />
    <transform name="to_world">
      <matrix value="0 0 1 -1.86805328 0 1 0 0 -1 0 0 0 0 0 0 1" />
    </transform>
    <bsdf type="twosided">
      <bsdf type="conductor">
        <string name="material" value="Al" />
      </bsdf>
    </bsdf>
  </shape>
  <shape type="ply" id="right">
    <string name="filename" value="right.ply" />
    <transform name="to_world">
      <matrix value="0 0 -1 1.86805328 0 1 0 0 1 0 0 0 0 0 0 1" />
    </transform>
    <bsdf type="twosided">
      <bsdf type="roughconductor">
        <string name="distribution" value="beckmann" />
        <float name="alpha" value="0.2703" />
        <rgb name="eta" value="0.687, 1.3949, 1.095" />
        <rgb name="k" value="2.7054, 2.8437, 1.7803" />
      </bsdf>
    </bsdf>
  </shape>
  <shape type="ply" id="object0_icosphere">
    <string name="filename" value="object0_icosphere.ply" />
    <transform name="to_world">
      <matrix value="0.128122763 -0.158143076 -0.190545716 0.535015481 -0.208393293 -0.189094874 0.0176433428 -0.732518809 -0.141661418 0.135141775 -0.198289685 0.145437719 0 0 0 1" />
    </transform>
    <bsdf type="conductor">
      <string name="material" value="Al" />
    </bsdf>
  </shape>
  <shape type="ply" id="object1_box">
    <string name="filename" value="object1_box.ply" />
    <transform name="to_world">
      <matrix value="0.0210116396 0.106017964 -0.611381918 -0.456912346 0.3282979 0.429209492 0.0906089739 -0.212838956 0.30545531 -0.468599438 -0.0553292049 0.567907727 0 0 0 1" />
    </transform>
    <boolean name="face_normals" value="true" />
    <bsdf type="plastic">
      <float name="int_ior" value="1.7" />
      <rgb name="diffuse_reflectance" value="0.7058, 0.7132, 0.7686" />
      <boolean name="nonlinear" value="false" />
    </bsdf>
  </shape>
  <shape type="ply" id="object2_bumpy">
    <string name="filename" value="object2_bumpy.ply" />
    <transform name="to_world">
      <matrix value="0.137401639 0.355529553 -0.14575934 0.299325623 -0.411482323 0.146359991 0.144406311 -0.72194893 0.171604755 0.0662814144 0.462972116 0.0647214955 0 0 0 1" />
    </transform>
    <bsdf type="dielectric">
      <float name="int_ior" value="1.412" />
    </bsdf>
  </shape>
  <shape type="ply" id="object3_cone">
    <string name="filename" value="object3_cone.ply" />
    <transform name="to_world">
      <matrix value="-0.20714027 0.0400807122 0.304985997 1.10168802 0.283682836 -0.307088885 0.11490721 -0.573584421 0.355682916 0.268267524 0.0859689265 -0.0525355617 0 0 0 1" />
    </transform>
    <bsdf type="roughplastic">
      <string name="distribution" value="ggx" />
      <float name="alpha" value="0.2575" />
      <float name="int_ior" value="1.631" />
      <rgb name="diffuse_reflectance" value="0.2831, 0.4168, 0.2884" />
      <boolean name="nonlinear" value="false" />
    </bsdf>
  </shape>
  <shape type="ply" id="light0">
    <string name="filename" value="light0.ply" />
    <transform name="to_world">
      <matrix value="0.99381082 -0.00207114726 0.111066489 0.421556801 0.0994185728 -0.429463615 -0.897595093 1.0760306 0.0495580676 0.903081787 -0.426599677 -0.237867752 0 0 0 1" />
    </transform>
    <bsdf type="diffuse">
      <float name="reflectance" value="0" />
    </bsdf>
    <emitter type="area">
      <rgb name="radiance" value="0.10821, 85.70588, 39.31999" />
    </emitter>
  </shape>
  <sensor type="perspective">
    <float name="fov" value="58.884" />
    <string name="fov_axis" value="x" />
    <transform name="to_world">
      <matrix value="-0.933872892 -0.259134864 -0.246435678 -0.138544091 0 0.689127937 -0.724639694 0.29880715 0.357605119 -0.676721367 -0.643557899 0.831757029 0 0 0 1" />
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
