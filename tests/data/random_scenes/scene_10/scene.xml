<scene version="3.0.0">
  <integrator type="path">
    <integer name="max_depth" value="4" />
  </integrator>
  <shape type="ply" id="ground">
    <string name="filename" value="ground.ply" />
    <transform name="to_world">
      <matrix value="1 0 0 0 0 0 1 -1 0 -1 0 0 0 0 0 1" />
    </transform>
    <bsdf type="twosided">
      <bsdf type="plastic">
        <float name="int_ior" value="1.389" />
        <rgb name="diffuse_reflectance" value="0.4061, 0.5448, 0.3167" />
        <boolean name="nonlinear" value="false" />
      </bsdf>
    </bsdf>
  </shape>
  <shape type="ply" id="object0_hull">
    <string name="filename" value="object0_hull.ply" />
    <transform name="to_world">
      <matrix value="-0.911743928 0.00479798735 -0.163539979 1.06867187 0.0937953399 -0.608905155 -0.78091416 0.373016895 -0.0991246314 -0.62029993 0.765303964 0.700200569 0 0 0 1" />
    </transform>
    <bsdf type="roughplastic">
      <string name="distribution" value="beckmann" />
      <float name="alpha" value="0.1287" />
      <float name="int_ior" value="1.342" />
      <rgb name="diffuse_reflectance" value="0.4879, 0.1697, 0.4362" />
      <boolean name="nonlinear" value="false" />
    </bsdf>
  </shape>
  <shape type="ply" id="object1_bumpy">
    <string name="filename" value="object1_bumpy.ply" />
    <transform name="to_world">
      <matrix value="-0.491523311 -0.420179585 0.398031787 -0.351773884 0.156254455 -0.721351593 -0.41777977 -0.0300789415 0.427208058 -0.219597123 0.610760604 -0.709190482 0 0 0 1" />
    </transform>
    <boolean name="face_normals" value="true" />
    <bsdf type="diffuse">
      <rgb name="reflectance" value="0.8784, 0.4431, 0.3363" />
    </bsdf>
  </shape>
  <shape type="ply" id="object2_bumpy">
    <string name="filename" value="object2_bumpy.ply" />
    <transform name="to_world">
      <matrix value="-0.498402989 0.244785467 0.644828762 -0.623877897 0.406911706 -0.94370947 0.306506512 -0.115936127 0.870220131 0.581471539 0.225992812 -1.11392491 0 0 0 1" />
    </transform>
    <bsdf type="dielectric">
      <float name="int_ior" value="1.462" />
    </bsdf>
  </shape>
  <shape type="ply" id="light0">
    <string name="filename" value="light0.ply" />
    <transform name="to_world">
      <matrix value="0.431781377 0 0 -0.89088691 0 0.431781377 0 0.967868943 0 0 0.431781377 0.691843646 0 0 0 1" />
    </transform>
    <boolean name="face_normals" value="true" />
    <bsdf type="twosided">
      <bsdf type="diffuse">
        <rgb name="reflectance" value="0.2179, 0.6555, 0.413" />
      </bsdf>
    </bsdf>
    <emitter type="area">
      <rgb name="radiance" value="4.6466, 0.60328, 0.82834" />
    </emitter>
  </shape>
  <sensor type="perspective">
    <float name="fov" value="55.84" />
    <string name="fov_axis" value="x" />
    <transform name="to_world">
      <matrix value="0.648450013 -0.367439764 -0.666708782 3.22821677 -0 0.875799598 -0.482674905 1.69486312 0.761257237 0.312990548 0.567912261 -3.18871261 0 0 0 1" />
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
